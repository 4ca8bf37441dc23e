# Announced (reliable, transient local) by the loop node when an experiment starts, so that the
# reference and feed-forward nodes can produce its blocks ahead of time.
std_msgs/Header header
string experiment_id
string controller             # pi | pi_notch | composite | composite_tuned | composite_quiet | feedforward | open_loop
string reference_json         # the reference as a JSON signal spec (piezo_core.signals.make_signal)
float64[] samples             # the reference itself when reference_json is {"kind": "samples"}: um, or V (open_loop)
uint64 total_samples
float64 sample_period_s       # s
uint64 settle_samples         # leading samples excluded from the metrics
uint32 block_size             # samples per block
uint32 model_version          # PiezoModel.model_version the experiment runs with
string bag_path               # where the recorder writes this experiment ("" = do not record)
string correction_id          # learned correction added to u_ff ("" = none); its samples below
float64[] correction_v        # V per sample (the LearnedCorrection's samples)
bool[] correction_clipped     # its clipped mask
string correction_reference_json   # the reference the correction was learned for ("" = reference_json; a periodic
                                   # reference's longer run continues it: piezo_core.learned.AppliedCorrection)
