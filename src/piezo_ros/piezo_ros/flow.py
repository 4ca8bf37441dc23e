"""Flow control of simulated experiments: a producer of blocks never runs more than a window of
blocks ahead of its slowest consumer -- the loop ahead of monitor and recorder (telemetry), the
reference node ahead of the loop (the loop acknowledges the feed-forward blocks it takes; the
feed-forward node in between turns each reference block into one feed-forward block at once).

A simulation computes samples faster than real time; reliable DDS with KEEP_ALL keeps every
block that a slower subscriber has not taken yet -- in the writer's history and in the reader's
-- so without flow control those queues, and the memory of every node, grow with the length of
the experiment.  Consumers publish a BlockAck every ``ACK_EVERY`` blocks they have processed
(:class:`Acker`); the loop waits in :meth:`ConsumerWindow.wait_room` before publishing block
``seq`` until every consumer of the experiment is at most ``window`` blocks behind (the reference
node, in a timer, asks :meth:`ConsumerWindow.has_room`).  A consumer that acknowledges nothing for
``timeout_s`` while it is waited for is given up for that experiment (and said so), so a dead
consumer never stalls a producer.  A real-time loop does not wait: the stage's clock does not stop.

:class:`ConsumerWindow` holds no ROS: the nodes feed it the acks they receive.
"""
import threading
import time

__all__ = ["ACK_EVERY", "WINDOW_BLOCKS", "ConsumerWindow", "Acker"]

ACK_EVERY = 10          # a consumer acknowledges every this many blocks (and the last)
WINDOW_BLOCKS = 100     # the loop runs at most this many blocks ahead of its slowest consumer


class ConsumerWindow:
    """Acknowledged progress of each consumer, per experiment (thread-safe)."""

    def __init__(self, window=WINDOW_BLOCKS, timeout_s=5.0, clock=time.monotonic, keep=8):
        if window < ACK_EVERY:
            raise ValueError("the flow-control window (%d blocks) must be at least ACK_EVERY (%d)"
                             % (window, ACK_EVERY))
        self.window, self.timeout_s, self.clock, self.keep = int(window), float(timeout_s), clock, int(keep)
        self._acks = {}               # experiment_id -> {consumer: (seq, time of the ack)}
        self._given_up = {}           # experiment_id -> {consumer}
        self._cv = threading.Condition()

    def ack(self, experiment_id, consumer, seq):
        with self._cv:
            acks = self._acks.setdefault(experiment_id, {})
            old = acks.get(consumer, (-2, 0.0))[0]
            acks[consumer] = (max(int(seq), old), self.clock())
            while len(self._acks) > self.keep:          # bounded: the oldest experiments go
                gone = next(iter(self._acks))
                self._acks.pop(gone)
                self._given_up.pop(gone, None)
            self._cv.notify_all()

    def consumers(self, experiment_id):
        with self._cv:
            return {c: s for c, (s, _) in self._acks.get(experiment_id, {}).items()}

    def _room(self, experiment_id, seq, newly):
        """True if block ``seq`` may go; consumers silent for ``timeout_s`` are given up (into ``newly``)."""
        now = self.clock()
        given_up = self._given_up.setdefault(experiment_id, set())
        behind = {c: (s, t) for c, (s, t) in self._acks.get(experiment_id, {}).items()
                  if c not in given_up and seq - s > self.window}
        for c, (s, t) in behind.items():
            if now - t > self.timeout_s:
                given_up.add(c)
                newly.append(c)
        return all(c in given_up for c in behind)

    def has_room(self, experiment_id, seq):
        """(may block ``seq`` go now, consumers given up by this call) -- for a producer that must not
        block (a timer callback)."""
        newly = []
        with self._cv:
            return self._room(experiment_id, seq, newly), newly

    def wait_room(self, experiment_id, seq, abort=lambda: False, poll_s=0.05):
        """Block until every consumer of ``experiment_id`` has processed block ``seq - window``
        (or has been silent for ``timeout_s``: then it is given up, and returned in the list);
        ``abort()`` true ends the wait.  Returns the consumers given up by this call."""
        newly = []
        with self._cv:
            while not self._room(experiment_id, seq, newly) and not abort():
                self._cv.wait(poll_s)
        return newly


class Acker:
    """A consumer's acknowledgements: :meth:`announce` when it takes on an experiment,
    :meth:`processed` after each block (publishes every ``ACK_EVERY`` blocks and on the last).
    ``publish(experiment_id, seq)`` sends one BlockAck."""

    def __init__(self, publish, every=ACK_EVERY):
        self.publish, self.every = publish, int(every)

    def announce(self, experiment_id):
        self.publish(experiment_id, -1)

    def processed(self, experiment_id, seq, last):
        if last or (seq + 1) % self.every == 0:
            self.publish(experiment_id, seq)
