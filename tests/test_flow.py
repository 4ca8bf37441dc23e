"""Flow control of simulated experiments (piezo_ros.flow): the loop waits for its slowest consumer."""
import threading
import time

import pytest

from piezo_ros.flow import ACK_EVERY, Acker, ConsumerWindow


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_no_consumer_no_wait_and_a_consumer_within_the_window_no_wait():
    w = ConsumerWindow(window=20, timeout_s=5.0)
    assert w.wait_room("e", 1000) == []                   # nobody acknowledges: nothing to wait for
    w.ack("e", "monitor", -1)
    assert w.wait_room("e", 19) == []                      # 19 - (-1) = 20 <= window
    assert w.consumers("e") == {"monitor": -1}


def test_waits_until_the_slowest_consumer_acknowledges():
    w = ConsumerWindow(window=20, timeout_s=30.0)
    w.ack("e", "monitor", 50)
    w.ack("e", "recorder", 5)
    done = threading.Event()

    def publish_block_40():
        w.wait_room("e", 40)                               # recorder 35 behind: wait
        done.set()
    th = threading.Thread(target=publish_block_40)
    th.start()
    assert not done.wait(0.2)
    w.ack("e", "recorder", 15)                             # still 25 behind
    assert not done.wait(0.2)
    w.ack("e", "recorder", 20)                             # 20 behind: room
    assert done.wait(5.0)
    th.join()
    w.ack("e", "recorder", 3)                              # an old ack arriving late never moves it back
    assert w.consumers("e")["recorder"] == 20


def test_a_silent_consumer_is_given_up_and_abort_ends_the_wait():
    clock = Clock()
    w = ConsumerWindow(window=10, timeout_s=5.0, clock=clock)
    w.ack("e", "dead", 0)
    stop = []
    assert w.wait_room("e", 100, abort=lambda: bool(stop.append(1)) or len(stop) > 2, poll_s=0.001) == []
    clock.t = 6.0
    assert w.wait_room("e", 100, poll_s=0.001) == ["dead"]      # silent 6 s > 5 s: given up, said once
    assert w.wait_room("e", 200, poll_s=0.001) == []
    w.ack("f", "dead", -1)                                       # a new experiment: waited for again
    clock.t = 7.0
    assert w.wait_room("f", 5, poll_s=0.001) == []


def test_bounded_memory_and_bad_window():
    w = ConsumerWindow(window=10, keep=3)
    for i in range(100):
        w.ack("e%d" % i, "monitor", 0)
    assert [w.consumers("e%d" % i) for i in (96, 97, 98, 99)] == [{}, {"monitor": 0}, {"monitor": 0}, {"monitor": 0}]
    with pytest.raises(ValueError, match="at least ACK_EVERY"):
        ConsumerWindow(window=ACK_EVERY - 1)


def test_acker_acknowledges_every_n_blocks_and_the_last():
    sent = []
    a = Acker(lambda e, s: sent.append((e, s)), every=10)
    a.announce("e")
    for seq in range(25):
        a.processed("e", seq, last=seq == 24)
    assert sent == [("e", -1), ("e", 9), ("e", 19), ("e", 24)]


def test_window_bounds_the_lead_of_a_fast_producer_over_a_slow_consumer():
    """A producer thread as fast as it can, a consumer taking a block every millisecond: the lead
    never exceeds the window plus one acknowledgement interval."""
    w = ConsumerWindow(window=30, timeout_s=30.0)
    produced, lead = [0], []
    consumer_seq = [-1]
    w.ack("e", "slow", -1)

    def consume():
        while consumer_seq[0] < 499:
            if consumer_seq[0] < produced[0] - 1:
                consumer_seq[0] += 1
                if (consumer_seq[0] + 1) % ACK_EVERY == 0 or consumer_seq[0] == 499:
                    w.ack("e", "slow", consumer_seq[0])
            time.sleep(0.001)
    th = threading.Thread(target=consume)
    th.start()
    for seq in range(500):
        w.wait_room("e", seq)
        produced[0] = seq + 1
        lead.append(seq - consumer_seq[0])
    th.join(30)
    assert max(lead) <= 30 + ACK_EVERY, max(lead)
