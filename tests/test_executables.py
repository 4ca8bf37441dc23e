"""Every executable of the ament_python packages is found as ``ros2 run`` finds it, starts with
``--ros-args -p ...`` / ``--params-file``, and exits cleanly (code 0) on SIGINT."""
import importlib.metadata
import os
import signal
import subprocess
import time

import pytest
import yaml

from conftest import wait_for

pytestmark = pytest.mark.ros

PARAM = {  # one real parameter per executable, set on the command line
    "loop_node": "block_size:=500", "reference_node": "blocks_per_tick:=20", "feedforward_node": "model_file:=''",
    "monitor_node": "diagnostics_period_s:=0.5", "recorder_node": "close_after_s:=1.0",
    "ident_node": "loop_delay_samples:=2", "learning_node": "trials:=4", "target_emulator": "allow_v1:=true",
    "piezo_replay": None, "piezo_ctl": None,
    "feedback_node": "block_size:=200", "plant_node": "stage_seed:=3", "launch_graph": None,
}


def console_scripts():
    out = []
    for dist in importlib.metadata.distributions():
        name = (dist.metadata["Name"] or "").replace("-", "_")   # setuptools normalises _ to -
        if name.startswith("piezo_"):
            for ep in dist.entry_points:
                if ep.group == "console_scripts":
                    out.append((name, ep.name))
    return sorted(set(out))


def test_every_package_declares_what_it_should():
    found = {exe for _, exe in console_scripts()}
    assert found == set(PARAM), "an executable without a test parameter, or a parameter without executable"


@pytest.mark.parametrize("pkg, exe", console_scripts())
def test_executable_starts_and_exits_cleanly_on_sigint(ros, tmp_path, pkg, exe):
    from piezo_bringup.launcher import default_params_file, executable_path
    path = executable_path(pkg, exe)
    assert path.endswith(os.path.join("lib", pkg, exe))
    if exe in ("piezo_replay", "piezo_ctl"):      # CLIs, not nodes
        p = subprocess.run([path, "--help"], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and ("analyse" if exe == "piezo_replay" else "lifecycle") in p.stdout
        return
    if exe == "launch_graph":
        cmd = [path, "--graph", "sim", "--log-dir", str(tmp_path)]
        node_name = "loop_node"
    else:
        cmd = [path, "--ros-args", "--params-file", default_params_file(), "-p", PARAM[exe]]
        node_name = exe
    p = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        if exe == "launch_graph":     # SIGINT only once the whole graph is up, as a user would
            line = ""
            end = time.monotonic() + 90
            while "graph up" not in line and p.poll() is None and time.monotonic() < end:
                line = p.stdout.readline()
            assert "graph up" in line, line
            # the domain it runs on, for piezo_ctl to attach to (tools/with-env.sh picks one per command)
            assert "on ROS_DOMAIN_ID %s " % os.environ.get("ROS_DOMAIN_ID", "0") in line, line
        assert wait_for(lambda: node_name in ros.get_node_names() or p.poll() is not None, 60)
        assert p.poll() is None, p.stdout.read()
        if PARAM.get(exe):
            pname, _, value = PARAM[exe].partition(":=")
            expected = yaml.safe_load(value)
            assert _param(ros, node_name, pname) == expected
        time.sleep(0.3)
    finally:
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out


def _param(ros, node, name):
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python
    from conftest import call_service
    cli = ros.create_client(GetParameters, "/%s/get_parameters" % node)
    try:
        res = call_service(cli, GetParameters.Request(names=[name]), 20, again_s=2.0)   # a query: may be asked again
        return parameter_value_to_python(res.values[0]) if res.values else None
    finally:
        ros.destroy_client(cli)


def test_malformed_parameter_is_refused_with_a_reason(ros, tmp_path):
    from piezo_bringup.launcher import executable_path
    p = subprocess.run([executable_path("piezo_feedback", "loop_node"), "--ros-args", "-p",
                        "feedforward_source:=carrier_pigeon"], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0
    assert "feedforward_source" in (p.stdout + p.stderr)
