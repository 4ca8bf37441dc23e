# A block consumer's progress, for the flow control of simulated experiments: `consumer` has
# processed every block of `experiment_id` on `topic` up to block `seq` (-1: it will consume this
# experiment, nothing processed yet). A producer does not run more than a window of blocks ahead
# of its slowest consumer, so no queue between them grows with the experiment's length:
# monitor and recorder acknowledge /piezo/telemetry, the loop node /piezo/feedforward.
std_msgs/Header header        # when the consumer processed block seq
string consumer               # the consumer's node name
string topic                  # the topic of the blocks acknowledged
string experiment_id
int64 seq
