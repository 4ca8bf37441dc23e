"""The ros2 launch files (launch_ros is not installable here): each parses, names only executables
and parameter files that exist, and uses the same YAML as the project's launcher."""
import ast
import glob
import os

import pytest


def launch_files():
    from ament_index_python.packages import get_package_share_directory
    return sorted(glob.glob(os.path.join(get_package_share_directory("piezo_bringup"), "launch", "*.launch.py")))


def test_there_are_launch_files():
    names = {os.path.basename(p) for p in launch_files()}
    assert {"sim_composite.launch.py", "multi_process.launch.py", "identification.launch.py",
            "bridge.launch.py"} <= names


@pytest.mark.parametrize("path", launch_files(), ids=os.path.basename)
def test_launch_file_names_real_executables_and_the_shared_yaml(path):
    from piezo_bringup.launcher import NODES, default_params_file, executable_path
    tree = ast.parse(open(path).read(), path)
    fn = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description"]
    assert fn, "no generate_launch_description()"
    nodes = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "Node"]
    assert nodes
    # the loop node, a lifecycle node, comes from the shared action (configured and activated by events)
    managed = [c for c in ast.walk(tree)
               if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "managed_loop_node"]
    assert len(managed) == 1 and not any(k.value.value == "loop_node" for c in nodes for k in c.keywords
                                         if k.arg == "name")
    for call in nodes:
        kw = {k.arg: k.value for k in call.keywords}
        pkg, exe = kw["package"].value, kw["executable"].value
        assert os.access(executable_path(pkg, exe), os.X_OK)
        assert NODES[kw["name"].value] == (pkg, exe)
        assert "parameters" in kw
        # every node in the file's namespace argument (one graph per axis)
        assert isinstance(kw.get("namespace"), ast.Name) and kw["namespace"].id == "ns", ast.dump(call)
    assert [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "namespace_argument"]
    assert len(managed[0].args) == 2 and getattr(managed[0].args[1], "id", "") == "ns"
    # the parameter file: share/piezo_bringup/config/graph.yaml, the launcher's default
    strings = {c.value for c in ast.walk(tree) if isinstance(c, ast.Constant) and isinstance(c.value, str)}
    assert {"piezo_bringup", "config", "graph.yaml"} <= strings
    assert os.path.isfile(default_params_file()) and default_params_file().endswith("config/graph.yaml")


def _started_and_watched(path):
    """(the nodes a launch file starts, the nodes its monitor is told to watch)."""
    tree = ast.parse(open(path).read(), path)
    started, watched = set(), None
    for call in (c for c in ast.walk(tree) if isinstance(c, ast.Call)):
        if getattr(call.func, "id", "") == "managed_loop_node":
            started.add("loop_node")
        if getattr(call.func, "id", "") != "Node":
            continue
        kw = {k.arg: k.value for k in call.keywords}
        started.add(kw["name"].value)
        for d in (c for c in ast.walk(kw["parameters"]) if isinstance(c, ast.Dict)):
            for k, v in zip(d.keys, d.values):
                if getattr(k, "value", None) == "watch_nodes":
                    watched = set(v.value.split(","))
    return started, watched


@pytest.mark.parametrize("path", launch_files(), ids=os.path.basename)
def test_the_monitor_watches_every_other_node_the_launch_file_starts(path):
    started, watched = _started_and_watched(path)
    assert watched == started - {"monitor_node"}, (sorted(started), sorted(watched or ()))


def test_the_bridge_and_learning_launch_files_start_the_launchers_bridge_and_sim_graphs():
    from piezo_bringup.launcher import GRAPHS
    here = {os.path.basename(p): p for p in launch_files()}
    assert _started_and_watched(here["bridge.launch.py"])[0] == set(GRAPHS["bridge"])
    assert _started_and_watched(here["learning.launch.py"])[0] == set(GRAPHS["sim"])
    assert set(GRAPHS["hardware"]) == set(GRAPHS["bridge"]) - {"target_emulator"}


def test_the_bridge_launch_files_target_arguments_default_to_the_parameter_files_values():
    """bridge_host / bridge_port (the loop node's target, and the emulator's port) default to what
    graph.yaml says, so the launch file and the project's launcher start the same graph."""
    import yaml
    from piezo_bringup.launcher import default_params_file
    path = {os.path.basename(p): p for p in launch_files()}["bridge.launch.py"]
    tree = ast.parse(open(path).read(), path)
    args = {}
    for call in (c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") ==
                 "DeclareLaunchArgument"):
        kw = {k.arg: k.value.value for k in call.keywords if isinstance(k.value, ast.Constant)}
        args[call.args[0].value] = kw.get("default_value")
    doc = yaml.safe_load(open(default_params_file()))
    loop, emu = doc["/**/loop_node"]["ros__parameters"], doc["/**/target_emulator"]["ros__parameters"]
    assert args["bridge_host"] == loop["bridge_host"]
    assert int(args["bridge_port"]) == loop["bridge_port"] == emu["port"]
    assert "key_file" in args and args["key_file"] is None          # no default: the key must be given
    # the port is typed for both nodes, the model requirement as a bool (a launch argument is a string)
    calls = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "ParameterValue"]
    assert sorted({k.arg: getattr(k.value, "id", None) for k in c.keywords}["value_type"] for c in calls) == [
        "bool", "int"]


def test_the_bridge_launch_file_requires_a_measured_model_on_your_own_target_as_the_hardware_graph_does():
    """require_model_check defaults to "not the emulator": evaluated here as launch's PythonExpression
    evaluates it, for each value of the emulator argument, against the launcher's graphs."""
    from piezo_bringup.launcher import GRAPHS, default_params_file
    import yaml
    path = {os.path.basename(p): p for p in launch_files()}["bridge.launch.py"]
    tree = ast.parse(open(path).read(), path)
    call, = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") ==
             "DeclareLaunchArgument" and c.args[0].value == "require_model_check"]
    expr = {k.arg: k.value for k in call.keywords}["default_value"]
    assert expr.func.id == "PythonExpression"
    parts = expr.args[0].elts

    def evaluate(emulator):
        text = "".join(p.value if isinstance(p, ast.Constant) else
                       {"emulator": emulator}[p.args[0].value] for p in parts)   # LaunchConfiguration(...)
        return str(eval(text))                       # what PythonExpression returns
    loop = yaml.safe_load(open(default_params_file()))["/**/loop_node"]["ros__parameters"]
    assert yaml.safe_load(evaluate("true")) is False is loop["require_model_check"]
    assert yaml.safe_load(evaluate("True")) is False
    assert yaml.safe_load(evaluate("false")) is True is GRAPHS["hardware"]["loop_node"]["require_model_check"]
    assert "require_model_check" not in GRAPHS["bridge"]["loop_node"]


def test_graph_yaml_covers_every_node():
    import yaml
    from piezo_bringup.launcher import NODES, default_params_file
    doc = yaml.safe_load(open(default_params_file()))
    keys = {"/**/" + n for n in NODES}           # in every namespace: one graph per axis takes the same file
    assert keys <= set(doc)
    assert all("ros__parameters" in doc[k] for k in keys)


def test_the_managed_loop_node_action_names_the_real_lifecycle_executable():
    import piezo_bringup.launch_actions as la                 # importable without launch / launch_ros
    from piezo_bringup.launcher import MANAGED, NODES, executable_path
    tree = ast.parse(open(la.__file__).read())
    calls = [c for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "id", "") == "LifecycleNode"]
    assert len(calls) == 1
    kw = {k.arg: k.value for k in calls[0].keywords}
    pkg, exe, name = kw["package"].value, kw["executable"].value, kw["name"].value
    assert name in MANAGED and NODES[name] == (pkg, exe) and os.access(executable_path(pkg, exe), os.X_OK)
    names = {getattr(n, "attr", None) for n in ast.walk(tree)}
    assert {"TRANSITION_CONFIGURE", "TRANSITION_ACTIVATE"} <= names
