"""A separate process for the DDS profile test: ``writer DEPTH N LINGER_S`` or ``reader DEPTH``.

The writer waits for the reader, says "ready", waits for a line on stdin, sends N samples of
60 kB and a last 3-byte one on a reliable topic (history DEPTH), says "sent", spins LINGER_S and
exits -- as a node stopped by SIGINT answers its goal and spins a moment before it goes.  The
reader says "up" and prints "last after K" when the last sample arrives (K big ones before it)."""
import sys
import time

import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import UInt8MultiArray

TOPIC = "/dds_burst"


def _qos(depth):
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)


def writer(depth, n, linger_s):
    node = rclpy.create_node("dds_burst_writer")
    pub = node.create_publisher(UInt8MultiArray, TOPIC, _qos(depth))
    while pub.get_subscription_count() < 1:
        rclpy.spin_once(node, timeout_sec=0.05)
    end = time.monotonic() + 1.0               # the reader's side of the match too
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print("ready", flush=True)
    sys.stdin.readline()
    big = UInt8MultiArray(data=bytes(60000))
    for _ in range(n):
        pub.publish(big)
    pub.publish(UInt8MultiArray(data=b"end"))
    print("sent", flush=True)
    end = time.monotonic() + linger_s
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()


def reader(depth):
    node = rclpy.create_node("dds_burst_reader")
    count = [0]

    def on_msg(m):
        if len(m.data) == 3:
            print("last after %d" % count[0], flush=True)
        else:
            count[0] += 1
    node.create_subscription(UInt8MultiArray, TOPIC, on_msg, _qos(depth))
    print("up", flush=True)
    try:
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.05)
    except KeyboardInterrupt:
        pass


if __name__ == "__main__":
    rclpy.init()
    try:
        if sys.argv[1] == "writer":
            writer(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]))
        else:
            reader(int(sys.argv[2]))
    finally:
        rclpy.try_shutdown()
