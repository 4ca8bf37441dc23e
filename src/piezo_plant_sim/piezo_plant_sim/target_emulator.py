"""Plant target emulator node: the hardware bridge's target, on the simulated stage, in its own process.

Binds UDP on 127.0.0.1:``port`` and runs :class:`piezo_plant_sim.target.TargetEmulator` in a
real-time thread (wall-clock paced at the stage's sample rate).  A microcontroller, FPGA or RT
box implements the same protocol (docs/bridge_protocol.md).  Publishes /diagnostics (1 Hz) with
its frame counters.
"""
import threading

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from piezo_core.stage import load_stage_profile
from piezo_ros.common import ParameterSet

from piezo_core import bridge_protocol as bp

from .target import TargetEmulator

FAULT_TEXT = {bp.FAULT_HEARTBEAT_LOST: "heartbeat lost: output ramped to the safe voltage",
              bp.FAULT_SENSOR: "sensor fault: output ramped to the safe voltage", bp.FAULT_UNDERRUN: "underrun"}

__all__ = ["TargetEmulatorNode", "main"]


class TargetEmulatorNode(Node):
    def __init__(self, **kw):
        super().__init__("target_emulator", **kw)
        self.params = ParameterSet(self, {
            "stage_profile": ("paper_stage", "simulated stage profile name or YAML path", None, None),
            "stage_seed": (-1, "sensor-noise seed (-1 = the profile's)", (-1, 2 ** 31 - 1), None),
            "port": (47800, "UDP port on 127.0.0.1", (1024, 65535), None),
            "heartbeat_timeout_s": (0.5, "no frame for this long: output ramps to the safe voltage, s", (0.01, 60.0),
                                    None),
            "safe_voltage_v": (0.0, "safe output voltage after a fault, V", (-1000.0, 1000.0), None),
            "safe_slew_v_per_s": (2000.0, "slew of the ramp to the safe voltage, V/s", (1.0, 1e6), None),
            "telemetry_samples": (200, "samples per telemetry frame", (10, 2000), None),
        })
        seed = self.params["stage_seed"]
        stage = load_stage_profile(self.params["stage_profile"], **({"seed": seed} if seed >= 0 else {}))
        from piezo_core.stage import SimulatedStage
        self.target = TargetEmulator(SimulatedStage(stage), port=self.params["port"],
                                     telemetry_samples=self.params["telemetry_samples"],
                                     heartbeat_timeout_s=self.params["heartbeat_timeout_s"],
                                     safe_voltage_v=self.params["safe_voltage_v"],
                                     safe_slew_v_per_s=self.params["safe_slew_v_per_s"])
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.target.serve, args=(self.stop,), daemon=True)
        self.thread.start()
        self.pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._diagnostics)
        self.get_logger().info("target emulator on udp://%s:%d, stage %s" % (self.target.address + (stage.name,)))

    def _diagnostics(self):
        st = DiagnosticStatus(name="piezo/target_emulator", hardware_id="udp:%d" % self.target.address[1])
        st.level = DiagnosticStatus.ERROR if self.target.fault else DiagnosticStatus.OK
        st.message = ("fault %d (%s)" % (self.target.fault, FAULT_TEXT.get(self.target.fault, "?"))
                      if self.target.fault else "ok")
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
