# Everything the controllers need, identified on the stage. Published latched (transient local);
# the same content is the model YAML file (piezo_core.model_file; mapping in piezo_ros.conversions).
std_msgs/Header header
uint32 schema_version         # version of the model file schema
uint32 model_version          # increases with every newly identified model
string source                 # where it came from (identification run id, file path)
float64 sample_rate_hz        # Hz
BoucWenParams bouc_wen
float64 bouc_wen_fitness      # paper Eq. 2, as a fraction (0.02 = 2 %); NaN if unknown
LinearModel linear
string inverse_method         # G^-1 form: exact | epsilon
float64 inverse_epsilon_s     # epsilon of the proper inverse of Eq. 6, s
float64 preview_samples       # feed-forward look-ahead, samples (loop delay + ZOH)
NotchParams[] notches         # cascaded notch sections (empty: no notch)
PIParams pi                   # PI used with the notch (paper: kp 0.73, ki 280)
PIParams pi_without_notch     # PI used without the notch (paper: kp 0.73, ki 20)
bool has_pi_tuned
PIParams pi_tuned             # auto-tuned to a phase margin (valid when has_pi_tuned)
float64 pi_tuned_target_phase_margin_deg
bool has_pi_quiet
PIParams pi_quiet             # pi scaled to cross over at a few Hz, for learned references (valid when has_pi_quiet)
float64 pi_quiet_crossover_hz
int32 loop_delay_samples      # loop delay assumed by the discrete design, samples
float64 u_min_v               # amplifier command range, V
float64 u_max_v
float64 slew_rate_v_per_s     # command slew-rate limit, V/s
# The measured frequency response identification fitted G to (hysteresis output -> position, the
# loop delay included), decimated; empty when unknown.  Iterative learning checks convergence on it.
float64[] frf_f_hz
float64[] frf_re
float64[] frf_im
float64[] frf_coherence
