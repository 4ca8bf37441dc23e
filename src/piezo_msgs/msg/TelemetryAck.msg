# A telemetry consumer's progress, for the flow control of simulated experiments: `consumer` has
# processed every TelemetryBlock of `experiment_id` up to block `seq` (-1: it will consume this
# experiment, nothing processed yet). A simulation does not run more than a window of blocks
# ahead of its slowest consumer, so no queue between them grows with the experiment's length.
std_msgs/Header header        # when the consumer processed block seq
string consumer               # the consumer's node name
string experiment_id
int64 seq
