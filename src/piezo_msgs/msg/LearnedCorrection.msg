# A feed-forward correction learned by iterative learning control (piezo_core.learned): added to
# u_ff = H^-1 G^-1 (y_r) sample by sample in experiments that name its id (RunExperiment.correction_id).
# Published latched by the learning node; the loop node keeps the latest ones.  The same content is a
# versioned .npz file (piezo_core.learned.LearnedCorrection.save).
std_msgs/Header header
string correction_id          # "lc-" + 16 hex digits: a hash of everything below
string reference_json         # the reference it belongs to (canonical JSON signal spec)
string controller             # the controller it was learned under (e.g. composite)
uint32 model_version          # the model it was learned with
float64 sample_rate_hz        # Hz
uint32 trial                  # the trial whose correction this is
float64 e_rms_um              # that trial's rms error over its metrics window, um
float64[] samples             # the correction, V, one per sample of the reference
bool[] clipped                # true where u_ff + correction was held at the voltage range or slew limit
string info_json              # learning settings and convergence figures (JSON)
