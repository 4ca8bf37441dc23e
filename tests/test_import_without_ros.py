"""The algorithm modules import (and run) in a process where rclpy cannot be imported."""
import subprocess
import sys

ALGORITHMS = [
    "piezo_core.bouc_wen", "piezo_core.stage", "piezo_core.sos", "piezo_core.signals", "piezo_core.metrics",
    "piezo_core.model_file", "piezo_core.validation",
    "piezo_feedforward.hysteresis", "piezo_feedforward.inverse_dynamics", "piezo_feedforward.feedforward",
    "piezo_feedback.notch", "piezo_feedback.pi", "piezo_feedback.kernel", "piezo_feedback.loop_analysis",
    "piezo_feedback.controller_config", "piezo_core.controller_table",
    "piezo_ident.pso", "piezo_ident.bouc_wen_fit", "piezo_ident.frf", "piezo_ident.levy", "piezo_ident.design",
    "piezo_ident.identify", "piezo_core.jit", "piezo_core.block", "piezo_core.bridge_protocol", "piezo_feedback.guard",
    "piezo_feedback.runner", "piezo_feedback.bridge", "piezo_feedforward.experiment",
]

CODE = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "rclpy" or name.startswith("rclpy.") or name.endswith("_msgs") or ".msg" in name:
            raise ImportError("blocked for this test: " + name)
sys.meta_path.insert(0, Block())
import importlib
for m in %r:
    importlib.import_module(m)
try:
    import rclpy
except ImportError:
    pass
else:
    raise SystemExit("rclpy imported")
assert not any(k.startswith("rclpy") for k in sys.modules)
from piezo_core.signals import Sine
from piezo_feedback.kernel import ClosedLoop
from piezo_feedback.controller_config import controller_config
from piezo_core.model_file import default_model_dict
cfg = controller_config(default_model_dict(), "pi_notch")
rec = ClosedLoop.from_design(cfg.notches, cfg.pi).run(Sine(10, 1, 5, duration_s=0.01).evaluate()[0])
from piezo_feedback.runner import ExperimentRequest, LoopRunner, SimulatedPlant
res = LoopRunner(SimulatedPlant(), default_model_dict()).run(ExperimentRequest(
    "composite", '{"kind": "sine", "frequency_hz": 10, "amplitude": 1, "offset": 5, "duration_s": 0.01}'))
assert res.success and res.n_samples == len(rec), res.message
print("ok", len(rec))
"""


def test_algorithms_import_and_run_without_rclpy():
    out = subprocess.run([sys.executable, "-c", CODE % (ALGORITHMS,)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok 200"
