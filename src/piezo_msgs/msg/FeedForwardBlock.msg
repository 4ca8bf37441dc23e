# Feed-forward u_ff = H^-1(G^-1(y_r)) for a block of reference samples (same indices as the ReferenceBlock).
std_msgs/Header header
string experiment_id
uint64 seq                    # block sequence number on this topic
uint64 first_sample           # experiment sample index k of u_ff_v[0]
uint64 total_samples          # number of samples of the whole experiment
float64 sample_period_s       # s
uint32 model_version          # PiezoModel.model_version the feed-forward was computed with
float64[] reference_um        # y_r, um
float64[] u_ff_v              # feed-forward voltage, V
bool last
