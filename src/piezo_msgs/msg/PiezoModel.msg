# Everything the controllers need, identified on the stage. Published latched (transient local);
# the same content is the model YAML file (piezo_core.model_file).
std_msgs/Header header
uint32 schema_version         # version of the model file schema
uint32 model_version          # increases with every newly identified model
string source                 # where it came from (identification run id, file path)
float64 sample_rate_hz        # Hz
BoucWenParams bouc_wen
float64 bouc_wen_fitness      # paper Eq. 2, as a fraction (0.02 = 2 %)
LinearModel linear
float64 inverse_epsilon_s     # epsilon of the proper inverse of Eq. 6, s
NotchParams[] notches         # cascaded notch sections (empty: no notch)
PIParams pi
int32 loop_delay_samples      # loop delay assumed by the discrete design, samples
float64 u_min_v               # amplifier command range, V
float64 u_max_v
float64 slew_rate_v_per_s     # command slew-rate limit, V/s
