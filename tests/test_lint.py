"""The source tree passes flake8 with the project's settings (.flake8: line length 120)."""
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..")


def test_flake8_passes_on_the_whole_tree():
    p = subprocess.run([sys.executable, "-m", "flake8", "src", "tests", "bench", "tools", "examples"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, "flake8 found:\n" + p.stdout + p.stderr


# the only modules that may name the simulated stage's true position, and what they do with it
TRUTH_MODULES = {
    "piezo_core/stage.py": "the stage: it has it",
    "piezo_feedback/kernel.py": "records it beside the measurement",
    "piezo_plant_sim/plant_node.py": "sends it beside the measurement (lockstep)",
    "piezo_feedback/feedback_node.py": "passes it on to the telemetry (lockstep)",
    "piezo_ros/conversions.py": "puts it into the TelemetryBlock",
    "piezo_bringup/bags.py": "reads it from a bag",
    "piezo_bringup/session.py": "hands it to the caller (ExperimentData)",
    "piezo_bringup/ctl.py": "saves it with the other arrays (run --save)",
    "piezo_bringup/beyond.py": "evaluation: e_true_rms_um",
    "piezo_bringup/replay.py": "plays bags recorded before the field existed",
}


def test_nothing_in_identification_or_control_names_the_stages_truth():
    """Identification, feed-forward, feedback, learning and the nodes that run them work from the
    measurement; the truth a simulated stage records is for evaluation only."""
    found = set()
    for base, _, files in os.walk(os.path.join(ROOT, "src")):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(base, f)
                with open(path, encoding="utf-8") as fh:
                    if "true_position" in fh.read():
                        found.add("/".join(os.path.relpath(path, os.path.join(ROOT, "src")).split(os.sep)[1:]))
    assert found <= set(TRUTH_MODULES), sorted(found - set(TRUTH_MODULES))
    assert "piezo_feedback/kernel.py" in found         # the scan sees the tree
