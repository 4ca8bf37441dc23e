"""Per-sample status bits of the loop: one home for the ROS-free code.

The values are those of piezo_msgs/TelemetryBlock (the wire contract) and of the bridge
protocol's TELEMETRY flags; ``tests/test_flags.py`` checks that they agree.
"""
__all__ = ["SATURATED", "SLEW_LIMITED", "FF_UNDERRUN", "SENSOR_FAULT", "SERVO_OFF", "SOFT_LIMIT", "SAFE_RAMP",
           "OVERRUN", "LEARNED_CLIPPED", "FOLLOWING_ERROR", "GROWING_ERROR"]

SATURATED = 1      # command clipped at the voltage range
SLEW_LIMITED = 2   # command clipped by the slew-rate limit
FF_UNDERRUN = 4    # no feed-forward sample in time
SENSOR_FAULT = 8   # measurement NaN, stuck or out of range
SERVO_OFF = 16     # feedback disabled (open loop)
SOFT_LIMIT = 32    # position soft limit reached
SAFE_RAMP = 64     # output ramping to the safe voltage after a fault
OVERRUN = 128      # real-time mode: a block finished more than one block late
LEARNED_CLIPPED = 256  # the learned feed-forward correction was clipped here (voltage range or slew)
FOLLOWING_ERROR = 512  # servo off after the rms following error exceeded the guard's limit
GROWING_ERROR = 1024   # servo off after the growth guard found the error growing (an unstable loop)
