"""The project's launcher: starts the graph's executables as processes, as ``ros2 run`` would.

Each executable is found through the ament index (``<prefix>/lib/<package>/<executable>``)
and started with ``--ros-args --params-file <yaml>`` (plus ``-p name:=value`` overrides);
the launcher waits until every node is visible in the ROS graph, brings the managed (lifecycle)
nodes up to *active* through their standard lifecycle services (configure, then activate), and
stops them with SIGINT, then SIGTERM/SIGKILL after a timeout, checking exit codes.  Importable (``Launcher``) and a
CLI (``launch_graph``).  A ``namespace`` puts the whole graph in it (``-r __ns:=/x``): one graph per
axis of a multi-axis stage, in one ROS domain, each with its own topics, actions and parameters.
On a full ROS 2 install the launch files in ``launch/`` start the same executables with the same
YAML.
"""
import argparse
import os
import signal
import subprocess
import sys
import time

__all__ = ["NODES", "GRAPHS", "MANAGED", "executable_path", "default_params_file", "change_state", "Launcher",
           "main"]

NODES = {
    "loop_node": ("piezo_feedback", "loop_node"),
    "reference_node": ("piezo_feedforward", "reference_node"),
    "feedforward_node": ("piezo_feedforward", "feedforward_node"),
    "monitor_node": ("piezo_bringup", "monitor_node"),
    "recorder_node": ("piezo_bringup", "recorder_node"),
    "ident_node": ("piezo_ident", "ident_node"),
    "learning_node": ("piezo_ident", "learning_node"),
    "target_emulator": ("piezo_plant_sim", "target_emulator"),
    "feedback_node": ("piezo_feedback", "feedback_node"),
    "plant_node": ("piezo_plant_sim", "plant_node"),
}
TELEMETRY_LISTENERS = ("monitor_node", "recorder_node")
MANAGED = ("loop_node",)        # lifecycle nodes: started unconfigured, brought up to active by the launcher
GRAPHS = {
    # the combined executor computes reference and feed-forward in process
    "sim": {"loop_node": {}, "monitor_node": {}, "recorder_node": {}, "ident_node": {}, "learning_node": {}},
    # reference and feed-forward nodes in processes of their own, blocks over DDS
    "multi": {"loop_node": {"feedforward_source": "topic"}, "reference_node": {}, "feedforward_node": {},
              "monitor_node": {}, "recorder_node": {}, "ident_node": {}, "learning_node": {}},
    # the loop closed by a real-time target over the UDP bridge (here: the emulator process); the
    # stage behind it is identified, checked and learned on through the loop as in simulation
    "bridge": {"target_emulator": {}, "loop_node": {"plant": "bridge"}, "monitor_node": {}, "recorder_node": {},
               "ident_node": {}, "learning_node": {}},
    # the same against your own target: no emulator; the loop node's bridge_host, bridge_port and
    # bridge_key_file (the target's key) come from the parameter file or the overrides.  A real stage
    # closes loops only on a model measured against it (its identification or model check through
    # the graph); override require_model_check to run the paper's stated model on it unmeasured
    "hardware": {"loop_node": {"plant": "bridge", "require_model_check": True}, "monitor_node": {},
                 "recorder_node": {}, "ident_node": {}, "learning_node": {}},
}


def executable_path(package, executable):
    """``<prefix>/lib/<package>/<executable>`` from the ament index, as ``ros2 run`` resolves it."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        raise FileNotFoundError("package %s is not in the ament index (AMENT_PREFIX_PATH)" % package) from None
    path = os.path.join(prefix, "lib", package, executable)
    if not os.access(path, os.X_OK):
        raise FileNotFoundError("no executable %s in %s" % (executable, os.path.dirname(path)))
    return path


def default_params_file():
    from ament_index_python.packages import get_package_share_directory
    return os.path.join(get_package_share_directory("piezo_bringup"), "config", "graph.yaml")


def change_state(node, name, transition, timeout_s=30.0, spin=True):
    """Trigger lifecycle ``transition`` ("configure", "activate", "deactivate", "cleanup", "shutdown")
    of node ``name`` through its lifecycle services, from ``node`` (spun here unless ``spin`` is
    False: a node an executor spins elsewhere); raises RuntimeError if the node refuses it,
    TimeoutError if it does not answer.  A lost request or answer is recovered
    (:class:`piezo_ros.lifecycle.LifecycleClient`)."""
    from piezo_ros.lifecycle import LifecycleClient
    with LifecycleClient(node, name, spin=spin) as lc:
        lc.change(transition, timeout_s)


def _fmt(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


class Launcher:
    """Starts and stops node processes; a context manager.

    Parameters
    ----------
    params_file : str
        ROS parameter YAML given to every process (default: piezo_bringup's graph.yaml).
    log_dir : str, optional
        Each process's stdout/stderr go to ``<log_dir>/<name>.log`` (default: inherited).
    namespace : str, optional
        Every node in this namespace ("/x"; default the root one).
    """

    def __init__(self, params_file=None, log_dir=None, namespace=None):
        from piezo_ros.common import normalize_namespace
        self.params_file = params_file or default_params_file()
        if not os.path.isfile(self.params_file):
            raise FileNotFoundError("parameter file %s not found" % self.params_file)
        self.namespace = normalize_namespace(namespace)
        self.log_dir = log_dir
        self.procs = {}
        self._logs = []
        self._key_dir = None
        #: the nodes whose DDS teardown hung at the last :meth:`stop` (they exited by their guard,
        #: ``piezo_ros.node_main``; known from their logs, so only with ``log_dir``)
        self.teardown_hung = []

    def bridge_key_file(self):
        """A bridge key made for this launcher's emulator graph: a new random key in a private
        temporary directory (mode 700, the file 600), removed again by :meth:`stop`."""
        if self._key_dir is None:
            import tempfile
            from piezo_core.bridge_protocol import write_key
            self._key_dir = tempfile.mkdtemp(prefix="piezo-bridge-")
            write_key(os.path.join(self._key_dir, "bridge.key"))
        return os.path.join(self._key_dir, "bridge.key")

    def start(self, name, overrides=None, node_name=None):
        pkg, exe = NODES[name]
        cmd = [executable_path(pkg, exe), "--ros-args", "--params-file", self.params_file]
        if self.namespace != "/":
            cmd += ["-r", "__ns:=" + self.namespace]
        for k, v in (overrides or {}).items():
            cmd += ["-p", "%s:=%s" % (k, _fmt(v))]
        out = None
        if self.log_dir:
            os.makedirs(self.log_dir, exist_ok=True)
            out = open(os.path.join(self.log_dir, name + ".log"), "w")
            self._logs.append(out)
        self.procs[name] = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT if out else None,
                                            start_new_session=True)
        return self.procs[name]

    def start_graph(self, graph="sim", overrides=None):
        """Start the nodes of ``GRAPHS[graph]``; ``overrides`` maps node -> {param: value}.

        The loop node is told how many telemetry subscribers of the graph to wait for before
        an experiment streams (monitor, recorder); the monitor which nodes to watch.  A graph with
        the target emulator shares one bridge key between emulator and loop node: the overrides'
        ``key_file`` (emulator) or ``bridge_key_file`` (loop node), else :meth:`bridge_key_file`.
        """
        nodes = GRAPHS[graph]
        overrides = overrides or {}
        listeners = sum(n in nodes for n in TELEMETRY_LISTENERS)
        key = {}
        if "target_emulator" in nodes:
            given = (overrides.get("target_emulator", {}).get("key_file")
                     or overrides.get("loop_node", {}).get("bridge_key_file"))
            key = {"target_emulator": {"key_file": given or self.bridge_key_file()},
                   "loop_node": {"bridge_key_file": given or self.bridge_key_file()}}
        for name, params in nodes.items():
            p = dict(params, **key.get(name, {}))
            if name == "loop_node":
                p["min_telemetry_subscribers"] = listeners
            if name == "monitor_node":
                p["watch_nodes"] = ",".join(n for n in nodes if n != "monitor_node")
            self.start(name, dict(p, **overrides.get(name, {})))

    def wait_ready(self, timeout_s=60.0, node=None, activate=True):
        """Wait until every started node appears in the ROS graph, then (``activate``) configure and
        activate the managed ones; raise if one dies, refuses or time runs out."""
        import rclpy
        from piezo_ros.common import nodes_up, qualified
        own = node is None
        if own:
            if not rclpy.ok():
                rclpy.init()
            node = rclpy.create_node("piezo_launcher_probe")
        try:
            want = set(self.procs)
            end = time.monotonic() + timeout_s
            while True:
                for name, p in self.procs.items():
                    if p.poll() is not None:
                        raise RuntimeError("%s exited with code %d during start-up" % (name, p.returncode))
                seen = nodes_up(node, self.namespace)
                if want <= seen:
                    break
                if time.monotonic() > end:
                    raise TimeoutError("nodes not up after %.0f s: %s" % (timeout_s, ", ".join(sorted(want - seen))))
                rclpy.spin_once(node, timeout_sec=0.1)
            for name in (n for n in MANAGED if n in self.procs) if activate else ():
                for transition in ("configure", "activate"):
                    try:
                        change_state(node, qualified(self.namespace, name), transition,
                                     max(end - time.monotonic(), 5.0), spin=own)
                    except RuntimeError as exc:
                        why = self._last_error(name)
                        raise RuntimeError("%s%s" % (exc, ": " + why if why else "")) from None
        finally:
            if own:
                node.destroy_node()

    def stop(self, timeout_s=15.0, check=True):
        """SIGINT every process, wait, escalate; returns {name: exit code}; raises on non-zero if ``check``."""
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {}
        end = time.monotonic() + timeout_s
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(max(end - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGUSR1)        # its threads' stacks into its log, to see where it hung
                time.sleep(0.5)
                self._native_stacks(name, p.pid)
                p.terminate()
                try:
                    codes[name] = p.wait(3.0)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[name] = p.wait()
        for f in self._logs:
            f.close()
        self._logs = []
        from piezo_ros.node_main import TEARDOWN_HUNG
        self.teardown_hung = sorted(n for n in self.procs if self._log_says(n, TEARDOWN_HUNG))
        for n in self.teardown_hung:
            print("launcher: %s's DDS teardown hung; it exited by its guard (stacks in %s)"
                  % (n, os.path.join(self.log_dir, n + ".log")), file=sys.stderr)
        self.procs = {}
        if self._key_dir is not None:
            import shutil
            shutil.rmtree(self._key_dir, ignore_errors=True)
            self._key_dir = None
        bad = {n: c for n, c in codes.items() if c != 0}
        if check and bad:
            raise RuntimeError("nodes exited uncleanly: %s" % bad)
        return codes

    def _log_lines(self, name, prefix):
        """The lines of a node's log that start with ``prefix`` ([] without a log)."""
        if not self.log_dir:
            return []
        try:
            with open(os.path.join(self.log_dir, name + ".log"), errors="replace") as f:
                return [line.strip() for line in f if line.startswith(prefix)]
        except OSError:
            return []

    def _log_says(self, name, text):
        return bool(self._log_lines(name, text))

    def _last_error(self, name):
        """The last ERROR line of a node's log, without its logger prefix ("" without a log)."""
        errors = self._log_lines(name, "[ERROR]")
        return errors[-1].split("]: ", 1)[-1] if errors else ""

    def _native_stacks(self, name, pid):
        """A hung process's native stacks, every thread's, appended to its log."""
        if not self.log_dir:
            return
        from piezo_ros.node_main import native_stacks
        out = native_stacks(pid)
        with open(os.path.join(self.log_dir, name + ".log"), "a") as f:
            f.write("\n--- %s hung at SIGINT: native stacks (gdb) ---\n%s" % (name, out))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop(check=exc[0] is None)


def _parse_overrides(items):
    out = {}
    for it in items or ():
        key, _, val = it.partition("=")
        node, _, param = key.partition(".")
        if not (node and param and _):
            raise SystemExit("--set needs node.param=value, got %r" % it)
        out.setdefault(node, {})[param] = val
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="launch_graph", description="Start the piezo node graph (Ctrl-C stops it).")
    ap.add_argument("--graph", choices=sorted(GRAPHS), default="sim")
    ap.add_argument("--params-file", default=None, help="parameter YAML (default: piezo_bringup config/graph.yaml)")
    ap.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE", help="override a parameter")
    ap.add_argument("--log-dir", default=None)
    ap.add_argument("--namespace", default=None, help="every node in this namespace, e.g. /x (one graph per axis)")
    a = ap.parse_args(argv)
    try:
        launcher = Launcher(a.params_file, a.log_dir, a.namespace)
    except ValueError as exc:
        print("launch_graph: %s" % exc, file=sys.stderr)
        return 2
    launcher.start_graph(a.graph, _parse_overrides(a.set))
    try:
        launcher.wait_ready()
        print("launch_graph: %s graph up in %s on ROS_DOMAIN_ID %s (%s); Ctrl-C to stop"
              % (a.graph, launcher.namespace, os.environ.get("ROS_DOMAIN_ID", "0"), ", ".join(launcher.procs)),
              flush=True)
        signal.sigwait([signal.SIGINT, signal.SIGTERM])
    except KeyboardInterrupt:
        pass
    finally:
        codes = launcher.stop(check=False)
        print("launch_graph: stopped, exit codes %s" % codes, flush=True)
    return 0 if all(c == 0 for c in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
