"""``main()`` of every node: init, spin, clean exit 0 on SIGINT/SIGTERM, exit 2 with a clear message on bad setup.

One loop per process: every node spins in a SingleThreadedExecutor in the main thread.  Work
that blocks for long (an experiment, an identification) runs in a :class:`Worker` thread of the
node's own, awaited by an ``async`` action callback, so the executor keeps serving services,
subscriptions and cancel requests meanwhile.

Shutdown is ordered, never asynchronous: the signal handler only sets an event; the main loop
then tells every :class:`Worker` of the nodes to stop (running work aborts with its reason and
leaves the plant in its safe state), keeps spinning until that work has finished and its results are
sent, and only then destroys the nodes and the context.  (rclpy's own SIGINT handling raises
KeyboardInterrupt wherever the main thread happens to be -- inside message conversion, say --
and shuts the context down under callbacks still running in other threads: the occasional
SIGSEGV and hang seen with the MultiThreadedExecutor.)

The DDS teardown itself is guarded: once every node's own work has ended and its files are
closed, destroying the nodes and the context must finish within ``teardown_timeout_s``.  Fast DDS
2.14 can deadlock there when the other processes of a graph leave at the same moment (the main
thread waits in ``DomainParticipant::set_listener`` for a discovery callback that waits for a
lock; seen twice, in full test-suite runs).  The process then says so on stderr, with every
thread's Python and native stacks, and exits with its code: nothing of the node's is lost by then,
and Ctrl-C never leaves a process behind.
"""
import faulthandler
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

__all__ = ["run_nodes", "Worker", "StopRequested", "native_stacks", "TEARDOWN_HUNG"]

#: the first words of the line a process writes to stderr when its DDS teardown hung
TEARDOWN_HUNG = "warning: DDS teardown hung"


class StopRequested(RuntimeError):
    """Raised inside a worker's function when the node is shutting down."""


class Worker:
    """Blocking work in a thread of its own, awaited from an ``async`` rclpy callback.

    ``await worker.run(fn, *args)`` inside an async execute callback runs ``fn`` in a new thread
    and resumes the callback with its result (or exception) once it returns; the node's
    executor goes on spinning in between.  ``fn`` should poll :meth:`check` (or :attr:`stopping`)
    and give up cleanly when the node shuts down.
    """

    def __init__(self, node, name="work"):
        self.node = node
        self.name = name
        self.stopping = threading.Event()
        self._threads = set()
        self._lock = threading.Lock()

    def check(self):
        """Raise :class:`StopRequested` if the node is shutting down."""
        if self.stopping.is_set():
            raise StopRequested("%s is shutting down" % self.node.get_name())

    async def run(self, fn, *args):
        fut = Future()

        def body():
            try:
                fut.set_result(fn(*args))
            except BaseException as exc:          # handed to the awaiting callback
                fut.set_exception(exc)
            finally:
                with self._lock:
                    self._threads.discard(threading.current_thread())
                ex = self.node.executor
                if ex is not None:
                    ex.wake()                    # resume the awaiting callback now

        t = threading.Thread(target=body, name="%s-%s" % (self.node.get_name(), self.name), daemon=True)
        with self._lock:
            self._threads.add(t)
        t.start()
        return await fut

    def busy(self):
        with self._lock:
            return bool(self._threads)

    def request_stop(self):
        self.stopping.set()


def _workers(node):
    return [w for w in vars(node).values() if isinstance(w, Worker)]


def native_stacks(pid, timeout_s=60.0):
    """Every thread's native stack of process ``pid`` (gdb's ``thread apply all bt``), or why not:
    Python's own dump stops at the first C call, e.g. inside DDS."""
    gdb = shutil.which("gdb")
    if not gdb:
        return "no gdb installed: no native stacks"
    try:
        return subprocess.run([gdb, "-p", str(pid), "-batch", "-nx", "-ex", "thread apply all bt"],
                              capture_output=True, text=True, timeout=timeout_s).stdout
    except (OSError, subprocess.TimeoutExpired) as exc:
        return "gdb failed: %s" % exc


def _teardown_guard(timeout_s, code):
    """Arm the guard of the DDS teardown: after ``timeout_s`` the process reports the hang with its
    stacks and exits with ``code``.  Returns the timer (cancel it once the teardown is done)."""
    def fire():
        sys.stderr.write("%s: destroying the nodes and the DDS participant did not finish within %.1f s "
                         "(the nodes' work had ended, their files were closed); exiting with code %d "
                         "without it. Python stacks, then native stacks:\n" % (TEARDOWN_HUNG, timeout_s, code))
        sys.stderr.flush()
        faulthandler.dump_traceback(all_threads=True)
        sys.stderr.write(native_stacks(os.getpid(), timeout_s=6.0) + "\n")
        sys.stderr.flush()
        os._exit(code)
    t = threading.Timer(timeout_s, fire)
    t.daemon = True
    t.start()
    return t


def run_nodes(factories, args=None, stop_timeout_s=10.0, teardown_timeout_s=5.0):
    """Create the nodes from ``factories`` (callables) in one executor and spin until SIGINT/SIGTERM.

    Returns the process exit code: 0 after a clean stop, 2 on bad parameters (``ValueError``,
    message on stderr), 1 if a callback raised.  If destroying the nodes and the context takes
    longer than ``teardown_timeout_s`` (see the module's docstring), the process exits with that
    code from a guard thread, after saying so on stderr.
    """
    faulthandler.enable()          # a crash in a C extension prints the Python stack to stderr
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # a hung process: the launcher asks for the stacks
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    nodes = []
    code = 0
    ex = None
    try:
        for f in factories:
            nodes.append(f())
        ex = SingleThreadedExecutor()
        for n in nodes:
            ex.add_node(n)
        while not stop.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
        # ordered stop: running work aborts and answers while the executor still spins
        for n in nodes:
            for w in _workers(n):
                w.request_stop()
        # keep spinning: queued callbacks (a goal accepted just before the signal) still run, see the
        # stop and answer; running work finishes its safe stop
        t = time.monotonic()
        grace, end = t + 0.3, t + stop_timeout_s
        aborted = False
        while rclpy.ok() and time.monotonic() < end:
            busy = any(w.busy() for n in nodes for w in _workers(n))
            aborted = aborted or busy
            if not busy and time.monotonic() >= grace:
                break
            ex.spin_once(timeout_sec=0.05)
        if aborted:                # let the aborted work's results and statuses reach their clients
            end = time.monotonic() + 1.0
            while time.monotonic() < end and rclpy.ok():
                ex.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:
        pass
    except ValueError as exc:          # bad parameters / model / profile: say why, exit non-zero
        print("error: %s" % exc, file=sys.stderr)
        code = 2
    except Exception:
        import traceback
        traceback.print_exc()
        code = 1
    finally:
        if ex is not None:
            ex.shutdown()
        for n in nodes:
            close = getattr(n, "close", None)
            if close:
                close()
        guard = _teardown_guard(teardown_timeout_s, code)     # the nodes' own work is done and closed
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()
        guard.cancel()
        for s, h in old.items():
            signal.signal(s, h)
    return code
