# Tracking metrics of one experiment (paper Sect. 4.1), error(k) = x(k) - x_d(k).
std_msgs/Header header       # stamped with the time of the run's last sample
builtin_interfaces/Time run_start   # when sample 0 of the run was taken (its ExperimentSpec's stamp): tells runs of one id apart
string experiment_id
string controller             # pi | pi_notch | composite | composite_tuned | open_loop | ...
string reference              # sine | multisine | ...
float64[] frequencies_hz
float64 amplitude_um
float64 e_pv_um               # max(error) - min(error), um
float64 e_rms_um              # sqrt(mean(error^2)), um
float64 e_max_abs_um          # max |error|, um
uint64 first_sample           # first sample of the evaluation window
uint64 n_samples              # samples in the evaluation window
uint64 samples_received       # telemetry samples received so far
uint64 lost_blocks            # telemetry blocks missing by sequence number
bool complete                 # true once the last block arrived with no gap
