"""``main()`` of every node: init, spin, clean exit 0 on SIGINT, exit 2 with a clear message on bad setup."""
import faulthandler
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor

__all__ = ["run_nodes"]


def run_nodes(factories, args=None, threads=4):
    """Create the nodes from ``factories`` (callables) in one executor and spin until shutdown.

    ``threads=1`` spins a SingleThreadedExecutor: the lowest latency per callback, for nodes
    whose callbacks never block (the lockstep feedback and plant nodes).
    """
    faulthandler.enable()          # a crash in a C extension prints the Python stack to stderr
    rclpy.init(args=args)
    nodes = []
    code = 0
    try:
        for f in factories:
            nodes.append(f())
        ex = SingleThreadedExecutor() if threads == 1 else MultiThreadedExecutor(num_threads=threads)
        for n in nodes:
            ex.add_node(n)
        try:
            ex.spin()
        finally:
            ex.shutdown()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:          # bad parameters / model / profile: say why, exit non-zero
        print("error: %s" % exc, file=sys.stderr)
        code = 2
    finally:
        for n in nodes:
            close = getattr(n, "close", None)
            if close:
                close()
            n.destroy_node()
        rclpy.try_shutdown()
    return code
