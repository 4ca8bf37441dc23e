"""Plant target emulator node: the hardware bridge's target, on the simulated stage, in its own process.

Binds UDP on 127.0.0.1:``port`` and runs :class:`piezo_plant_sim.target.TargetEmulator` in a
real-time thread (wall-clock paced at the stage's sample rate).  A microcontroller, FPGA or RT
box implements the same protocol (docs/bridge_protocol.md).  Publishes /diagnostics (1 Hz) with
its frame counters.
"""
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from piezo_ros.common import STAGE_PARAMS, TOPIC_DIAGNOSTICS, Param, ParameterSet, diagnostic_name, stage_from_params

from piezo_core import bridge_protocol as bp

from .target import TargetEmulator, warm_up_kernel

FAULT_TEXT = {bp.FAULT_HEARTBEAT_LOST: "heartbeat lost: output ramped to the safe voltage",
              bp.FAULT_SENSOR: "sensor fault: output ramped to the safe voltage", bp.FAULT_UNDERRUN: "underrun",
              bp.FAULT_FOLLOWING: "following error: output ramped to the safe voltage"}

__all__ = ["TargetEmulatorNode", "main"]


class TargetEmulatorNode(Node):
    def __init__(self, **kw):
        warm_up_kernel()        # before the node appears in the graph: once visible, it answers at once
        super().__init__("target_emulator", **kw)
        self.params = ParameterSet(self, dict(STAGE_PARAMS, **{
            "port": Param(47800, "UDP port on 127.0.0.1", (1024, 65535), read_only=True),
            "heartbeat_timeout_s": Param(0.5, "no frame for this long: output ramps to the safe voltage, s",
                                         (0.01, 60.0), read_only=True),
            "safe_voltage_v": Param(0.0, "safe output voltage after a fault, V", (-1000.0, 1000.0), read_only=True),
            "safe_slew_v_per_s": Param(2000.0, "slew of the ramp to the safe voltage, V/s", (1.0, 1e6),
                                       read_only=True),
            "following_error_um": Param(6.0, "closed loop: the rms following error over 50 ms that trips the servo "
                                             "off (FAULT 4), um (0: off)", (0.0, 1e6), read_only=True),
            "telemetry_samples": Param(200, "samples per telemetry frame", (10, 2000), read_only=True),
            "key_file": Param("", "file holding the bridge's pre-shared key (hex, mode 600; protocol version 2)",
                              read_only=True),
            "allow_v1": Param(False, "without key_file, speak the unauthenticated protocol version 1 "
                                     "(the emulator binds loopback only)", read_only=True),
        }))
        from piezo_core.stage import SimulatedStage
        stage = stage_from_params(self.params)
        self.target = TargetEmulator(SimulatedStage(stage), port=self.params["port"],
                                     telemetry_samples=self.params["telemetry_samples"],
                                     heartbeat_timeout_s=self.params["heartbeat_timeout_s"],
                                     safe_voltage_v=self.params["safe_voltage_v"],
                                     safe_slew_v_per_s=self.params["safe_slew_v_per_s"],
                                     following_error_um=self.params["following_error_um"],
                                     key=bp.load_key(self.params["key_file"]) if self.params["key_file"] else None,
                                     allow_v1=self.params["allow_v1"])
        self.stop = threading.Event()
        self.died = ""                       # the real-time thread's exception, if it ever raises
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()
        self.pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        self.create_timer(1.0, self._diagnostics)
        self.get_logger().info("target emulator on udp://%s:%d, stage %s, protocol version %d"
                               % (self.target.address + (stage.name, self.target.version)))

    def _serve(self):
        try:
            self.target.serve(self.stop)
        except Exception as exc:             # a bug, not bad input (that is dropped and counted): say so loudly
            import traceback
            self.died = "%s: %s" % (type(exc).__name__, exc)
            self.get_logger().error("target thread died, the target no longer answers: %s\n%s"
                                    % (self.died, traceback.format_exc()))

    def _diagnostics(self):
        st = DiagnosticStatus(name=diagnostic_name(self, "piezo/target_emulator"),
                              hardware_id="udp:%d" % self.target.address[1])
        st.level = DiagnosticStatus.ERROR if self.target.fault or self.died else DiagnosticStatus.OK
        st.message = ("fault %d (%s)" % (self.target.fault, FAULT_TEXT.get(self.target.fault, "?"))
                      if self.target.fault else "ok")
        if self.died:
            st.message = "target thread died: %s" % self.died
        st.values = [KeyValue(key=k, value=str(v)) for k, v in sorted(self.target.counts.items())]
        st.values.append(KeyValue(key="u_v", value=repr(self.target.u_last)))
        arr = DiagnosticArray(status=[st])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub.publish(arr)

    def close(self):
        self.stop.set()
        self.thread.join(2.0)
        self.target.close()


def main(args=None):
    from piezo_ros.node_main import run_nodes
    return run_nodes([TargetEmulatorNode], args)


if __name__ == "__main__":
    raise SystemExit(main())
