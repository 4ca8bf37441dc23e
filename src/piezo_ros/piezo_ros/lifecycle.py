"""Lifecycle helpers for managed nodes (rclpy.lifecycle): the server's guard, and a client that
survives a lost request or a lost answer.

A service client that has discovered the server (``wait_for_service``) may still lose its first
exchange: the server's endpoints can match the client's a moment later (the race rmw_fastrtps
documents for services).  A query can simply be asked again; a transition cannot, blindly -- a second
ChangeState is refused if the first one did arrive.  :class:`LifecycleClient` therefore asks the node's
state when a transition has not been answered within ``ANSWER_AGAIN_S``: still the state it started
from means the request was lost and is sent again; the transition's destination means only the answer
was lost; a transition state ("configuring") means it is still running."""
import time

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from .client import first_answer

__all__ = ["guard_change_state", "LifecycleClient", "DESTINATION", "ANSWER_AGAIN_S"]

# the primary state each transition leads to, from the one state that has it
DESTINATION = {"configure": "inactive", "activate": "active", "deactivate": "inactive",
               "cleanup": "unconfigured", "shutdown": "finalized"}
ANSWER_AGAIN_S = 1.0         # a transition or a state query not answered by then: the state is asked


def guard_change_state(node):
    """Make ``node``'s change_state service refuse a transition its present state does not have
    (e.g. configure when finalized) with success=false, as rclcpp does: rclpy's raises instead, and
    the exception in the service callback ends the process."""
    for srv in node.services:
        if srv.srv_name.endswith("/change_state"):
            original = srv.callback

            def guarded(req, resp, original=original):
                try:
                    return original(req, resp)
                except _rclpy.RCLError as exc:
                    node.get_logger().error("lifecycle transition %d refused in state %s: %s"
                                            % (req.transition.id, node._state_machine.current_state[1], exc))
                    resp.success = False
                    return resp
            srv.callback = guarded


class LifecycleClient:
    """Transitions and state of the managed node ``name``, from ``node`` (spun here during a call
    unless ``spin`` is False: a node an executor spins elsewhere).  A relative ``name`` is in
    ``node``'s namespace ("loop_node"), an absolute one is fully qualified ("/x/loop_node").

    ``asked_again`` counts the state queries and transition requests sent again because no answer
    came; ``answers_lost`` the transitions found done by their node though their answer never came."""

    def __init__(self, node, name, spin=True):
        from lifecycle_msgs.srv import ChangeState, GetState
        self.node, self.name, self.spin = node, name, spin
        from .common import qualified
        fq = qualified(node.get_namespace(), name)
        self._change = node.create_client(ChangeState, fq + "/change_state")
        self._state = node.create_client(GetState, fq + "/get_state")
        self.asked_again = {"state": 0, "transition": 0}
        self.answers_lost = 0

    def close(self):
        self.node.destroy_client(self._change)
        self.node.destroy_client(self._state)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # the two requests; a test overrides them to lose one
    def _send_transition(self, transition, start):
        """ChangeState for ``transition`` from primary state ``start`` (shutdown has one id per state)."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        ids = {"configure": Transition.TRANSITION_CONFIGURE, "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE, "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": {"inactive": Transition.TRANSITION_INACTIVE_SHUTDOWN,
                            "active": Transition.TRANSITION_ACTIVE_SHUTDOWN}.get(
                                start, Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)}
        return self._change.call_async(ChangeState.Request(transition=Transition(id=ids[transition])))

    def _send_state(self):
        from lifecycle_msgs.srv import GetState
        return self._state.call_async(GetState.Request())

    def _wait(self, futures, until):
        """Until one of ``futures`` is done or the monotonic time ``until``."""
        import rclpy
        while not any(f.done() for f in futures) and time.monotonic() < until:
            if self.spin:
                rclpy.spin_once(self.node, timeout_sec=min(0.05, max(until - time.monotonic(), 0.0)))
            else:
                time.sleep(0.01)

    def _ready(self, timeout_s):
        for cli, what in ((self._change, "change_state"), (self._state, "get_state")):
            if not cli.wait_for_service(timeout_sec=timeout_s):
                raise TimeoutError("%s: no lifecycle %s service" % (self.name, what))

    def state(self, timeout_s=30.0):
        """The node's primary or transition state label ("unconfigured", "configuring", ...)."""
        self._ready(timeout_s)
        end = time.monotonic() + timeout_s
        done, again = first_answer(self._send_state)
        while True:
            self._wait([done], min(end, time.monotonic() + ANSWER_AGAIN_S))
            if done.done():
                return done.result().current_state.label
            if time.monotonic() >= end:
                raise TimeoutError("%s: its state not answered within %.0f s" % (self.name, timeout_s))
            self.asked_again["state"] += 1
            again()

    def change(self, transition, timeout_s=30.0):
        """Trigger ``transition`` ("configure", "activate", "deactivate", "cleanup", "shutdown");
        returns when the node has taken it; RuntimeError if the node refuses it, TimeoutError if it
        neither answers nor takes it within ``timeout_s``."""
        if transition not in DESTINATION:
            raise ValueError("unknown lifecycle transition %r (one of %s)" % (transition, ", ".join(DESTINATION)))
        end = time.monotonic() + timeout_s
        start = self.state(timeout_s)
        dest = DESTINATION[transition]
        sent = [self._send_transition(transition, start)]
        while True:
            self._wait(sent, min(end, time.monotonic() + ANSWER_AGAIN_S))
            answers = [f.result().success for f in sent if f.done()]
            if any(answers):
                return
            if answers:
                # refused; a request sent again is refused when the first one did arrive and did it
                if len(sent) > 1 and start != dest and self.state(max(end - time.monotonic(), 1.0)) == dest:
                    self.answers_lost += 1
                    return
                raise RuntimeError("%s refused to %s in state %s (its log says why)" % (self.name, transition, start))
            if time.monotonic() >= end:
                raise TimeoutError("%s: %s not answered within %.0f s" % (self.name, transition, timeout_s))
            now = self.state(max(end - time.monotonic(), 1.0))
            if now == dest and start != dest:
                self.answers_lost += 1                       # it did it; only the answer was lost
                return
            if now == start:
                self.asked_again["transition"] += 1           # the request never arrived
                sent.append(self._send_transition(transition, start))
            # else a transition state: still running
