"""The source tree passes flake8 with the project's settings (.flake8: line length 120)."""
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..")


def test_flake8_passes_on_the_whole_tree():
    p = subprocess.run([sys.executable, "-m", "flake8", "src", "tests", "bench", "tools", "examples"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, "flake8 found:\n" + p.stdout + p.stderr
