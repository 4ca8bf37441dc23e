# One sample of the loop, decimated from the telemetry blocks (the loop node publishes them
# best-effort on /piezo/samples at sample_topic_rate_hz; the recorder writes the same samples
# into every experiment bag) -- scalar fields that Foxglove and PlotJuggler plot as time series.
std_msgs/Header header        # stamp = the sample's time: the experiment's start (its ExperimentSpec stamp) + k T
string experiment_id
uint64 sample                 # sample index k in the experiment
float64 reference_um          # x_d, um
float64 position_um           # measured position x, um
float64 error_um              # x - x_d, um
float64 u_v                   # command after limits, V
float64 u_ff_v                # feed-forward part, V
uint32 flags                  # TelemetryBlock FLAG_* bits of this sample
