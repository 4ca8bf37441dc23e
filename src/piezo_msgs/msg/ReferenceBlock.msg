# A block of consecutive reference samples, published ahead of time (never one message per sample).
# Sample k of the experiment is at time t = k * sample_period_s; sample i of this block is k = first_sample + i.
std_msgs/Header header
string experiment_id          # the experiment this block belongs to
uint64 seq                    # block sequence number on this topic, 0, 1, 2, ... per experiment
uint64 first_sample           # experiment sample index k of position_um[0]
uint64 total_samples          # number of samples of the whole experiment
float64 sample_period_s       # s (50e-6 at 20 kHz)
float64[] position_um         # y_r, um
float64[] velocity_um_s       # dy_r/dt, um/s; empty when the reference carries no exact derivative
float64[] acceleration_um_s2  # d2y_r/dt2, um/s^2; empty when the reference carries no exact derivative
bool last                     # true on the final block of the experiment
