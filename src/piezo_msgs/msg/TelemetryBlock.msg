# What the loop did, sample by sample, for a block of consecutive samples. Reliable + KEEP_ALL;
# receivers prove completeness from seq (no gap) and first_sample (contiguous indices).
uint32 FLAG_SATURATED = 1        # command clipped at the voltage range
uint32 FLAG_SLEW_LIMITED = 2     # command clipped by the slew-rate limit
uint32 FLAG_FF_UNDERRUN = 4      # no feed-forward sample was available (u_ff held at 0 V, flagged)
uint32 FLAG_SENSOR_FAULT = 8     # measured position NaN, stuck or out of range
uint32 FLAG_SERVO_OFF = 16       # feedback disabled (open loop or servo off)
uint32 FLAG_SOFT_LIMIT = 32      # position soft limit reached
uint32 FLAG_SAFE_RAMP = 64       # output ramping to the safe voltage after a fault
uint32 FLAG_OVERRUN = 128        # real-time mode: this block finished later than one block behind its time
uint32 FLAG_LEARNED_CLIPPED = 256  # the learned feed-forward correction (ILC) was clipped here at the range or slew
uint32 FLAG_FOLLOWING_ERROR = 512  # servo off: the rms following error exceeded the loop guard's limit
uint32 FLAG_GROWING_ERROR = 1024   # servo off: the growth guard found the error growing (an unstable loop)

std_msgs/Header header
string experiment_id
uint64 seq                    # block sequence number on this topic
uint64 first_sample           # experiment sample index k of the first sample
uint64 total_samples          # number of samples of the whole experiment
float64 sample_period_s       # s
float64[] reference_um        # x_d = y_r, um
float64[] u_ff_v              # feed-forward, V
float64[] u_fb_v              # feedback (notch + PI), V
float64[] u_v                 # command written to the amplifier after limits, V
float64[] position_um         # measured position x (strain gauge, after ADC), um
float64[] error               # x - x_d, um (the paper's error(k))
uint32[] flags                # per-sample FLAG_* bits
float64[] true_position_um    # simulated stage only: its true position before sensor noise and ADC, um, for
                              # evaluation (nothing in control reads it); empty from hardware
bool last
