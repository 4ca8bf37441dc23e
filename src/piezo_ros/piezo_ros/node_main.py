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
lock; or in ``DataReaderImpl::stop`` for the event thread, which waits for a lock a receive thread
holds while it waits for the event thread; seen three times, in full test-suite runs).  The
process then says so on stderr, with every thread's Python and native stacks, and exits with its
code: nothing of the node's is lost by then, and Ctrl-C never leaves a process behind.

The guard needs no GIL (:class:`NativeExit`): the third deadlock hung inside rclpy's
``destroy_service`` with the GIL held, where a Python timer thread never runs.  Its deadline is a
POSIX timer whose expiry glibc hands to a thread of its own (``SIGEV_THREAD``), which calls libc's
``system()`` (the message and gdb's native stacks) and then ``_exit(code)`` directly, while
faulthandler's watchdog thread, also native, writes the Python stacks.  Where POSIX timers are
not available (not glibc) a Python timer thread does the same, for hangs that release the GIL.
"""
import ctypes
import faulthandler
import os
import shlex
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

__all__ = ["run_nodes", "Worker", "StopRequested", "native_stacks", "NativeExit", "TEARDOWN_HUNG"]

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


def _gdb_command(pid):
    """gdb's command line for every thread's native stack of ``pid`` (None without gdb)."""
    gdb = shutil.which("gdb")
    return [gdb, "-p", str(pid), "-batch", "-nx", "-ex", "thread apply all bt"] if gdb else None


def native_stacks(pid, timeout_s=60.0):
    """Every thread's native stack of process ``pid`` (gdb's ``thread apply all bt``), or why not:
    Python's own dump stops at the first C call, e.g. inside DDS."""
    cmd = _gdb_command(pid)
    if cmd is None:
        return "no gdb installed: no native stacks"
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s).stdout
    except (OSError, subprocess.TimeoutExpired) as exc:
        return "gdb failed: %s" % exc


class _Sigevent(ctypes.Structure):
    """glibc's ``struct sigevent`` (64 bytes) as ``SIGEV_THREAD`` uses it."""
    _fields_ = [("sigev_value", ctypes.c_void_p), ("sigev_signo", ctypes.c_int),
                ("sigev_notify", ctypes.c_int), ("sigev_notify_function", ctypes.c_void_p),
                ("sigev_notify_attributes", ctypes.c_void_p), ("_pad", ctypes.c_int * 8)]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1


def _libc_timers():
    """libc with ``timer_create`` & co. declared, or None where there are none (not glibc/Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.timer_create                                 # glibc >= 2.34 has them in libc itself
    except (OSError, AttributeError):
        try:
            libc = ctypes.CDLL("librt.so.1", use_errno=True)
        except OSError:
            return None
    try:
        libc.timer_create.argtypes = [ctypes.c_int, ctypes.POINTER(_Sigevent), ctypes.POINTER(ctypes.c_void_p)]
        libc.timer_settime.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
        libc.timer_delete.argtypes = [ctypes.c_void_p]
        base = ctypes.CDLL(None)
        return libc, ctypes.cast(base._exit, ctypes.c_void_p).value, ctypes.cast(base.system, ctypes.c_void_p).value
    except AttributeError:
        return None


class NativeExit:
    """Say ``message`` on stderr with every thread's stacks, then ``_exit(code)``, ``after_s`` from
    now, unless cancelled -- without the GIL, so also when the main thread hangs in C holding it.

    Two POSIX timers (``CLOCK_MONOTONIC``, ``SIGEV_THREAD``): at ``after_s`` glibc's timer thread
    calls ``system()`` on a shell line that prints the message and, where gdb is installed, every
    thread's native stack (bounded by ``gdb_timeout_s``); at ``after_s + gdb_timeout_s + 1`` it calls
    ``_exit(code)``.  faulthandler's watchdog thread dumps the Python stacks in between.  Nothing
    of it takes the GIL.  ``NativeExit.available()`` says whether this platform has the timers.
    """

    _libc = None

    @classmethod
    def available(cls):
        if cls._libc is None:
            cls._libc = _libc_timers() or False
        return bool(cls._libc)

    def __init__(self, after_s, code, message, gdb_timeout_s=4.0):
        if not self.available():
            raise OSError("no POSIX timers with SIGEV_THREAD here")
        if not (0 < after_s < 1e6) or not (0 <= code <= 255):
            raise ValueError("NativeExit: after_s must be in (0, 1e6) s and code in 0..255, got %r, %r"
                             % (after_s, code))
        exit_fn, system_fn = self._libc[1:]
        line = "printf '%%s\\n' %s >&2" % shlex.quote(message)
        gdb = _gdb_command(os.getpid())
        if gdb:      # stdout (the stacks) to our stderr, gdb's own chatter dropped
            line += "; sleep 0.3; timeout %g %s >&2 2>/dev/null" % (gdb_timeout_s, shlex.join(gdb))
        else:
            line += "; echo 'no gdb installed: no native stacks' >&2"
        self._line = ctypes.create_string_buffer(line.encode())   # kept alive while armed
        self._timers = []
        try:
            self._arm(after_s, system_fn, ctypes.cast(self._line, ctypes.c_void_p).value)
            self._arm(after_s + gdb_timeout_s + 1.0, exit_fn, code)
        except OSError:
            self.cancel()
            raise
        faulthandler.dump_traceback_later(after_s + 0.1, repeat=False, file=sys.stderr, exit=False)

    def _arm(self, after_s, fn, arg):
        libc = self._libc[0]
        ev = _Sigevent()
        ev.sigev_notify = _SIGEV_THREAD
        ev.sigev_notify_function = fn
        ev.sigev_value = arg
        tid = ctypes.c_void_p()
        if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(ev), ctypes.byref(tid)) != 0:
            raise OSError(ctypes.get_errno(), "timer_create: %s" % os.strerror(ctypes.get_errno()))
        self._timers.append(tid)
        its = _Itimerspec()
        its.it_value.tv_sec, its.it_value.tv_nsec = divmod(max(int(round(after_s * 1e9)), 1), 10 ** 9)
        if libc.timer_settime(tid, 0, ctypes.byref(its), None) != 0:
            raise OSError(ctypes.get_errno(), "timer_settime: %s" % os.strerror(ctypes.get_errno()))

    def cancel(self):
        """Disarm: nothing is said, the process goes on."""
        faulthandler.cancel_dump_traceback_later()
        for tid in self._timers:
            self._libc[0].timer_delete(tid)
        self._timers = []


class _PythonExit:
    """The same as :class:`NativeExit` from a Python timer thread, where there are no POSIX timers:
    it needs the GIL, so it ends only hangs that release it."""

    def __init__(self, after_s, code, message):
        def fire():
            sys.stderr.write(message + "\n")
            sys.stderr.flush()
            faulthandler.dump_traceback(all_threads=True)
            sys.stderr.write(native_stacks(os.getpid(), timeout_s=4.0) + "\n")
            sys.stderr.flush()
            os._exit(code)
        self._timer = threading.Timer(after_s, fire)
        self._timer.daemon = True
        self._timer.start()

    def cancel(self):
        self._timer.cancel()


def _teardown_guard(timeout_s, code):
    """Arm the guard of the DDS teardown: after ``timeout_s`` the process reports the hang with its
    stacks and exits with ``code``.  Returns the guard (``cancel()`` it once the teardown is done)."""
    message = ("%s: destroying the nodes and the DDS participant did not finish within %.1f s "
               "(the nodes' work had ended, their files were closed); exiting with code %d "
               "without it. Python stacks, then native stacks:" % (TEARDOWN_HUNG, timeout_s, code))
    if NativeExit.available():
        try:
            return NativeExit(timeout_s, code, message)
        except OSError as exc:              # e.g. out of timers: say so, keep the Python guard
            sys.stderr.write("warning: no GIL-free teardown guard (%s)\n" % exc)
    return _PythonExit(timeout_s, code, message)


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
