"""Replay of recorded experiments (rosbag2 MCAP bags, read with rosbags' AnyReader alone).

CLI ``piezo_replay`` (and the functions of the same names):

* ``analyse BAG``  -- metrics and an error plot from the bag alone; equal to the live ones.
* ``rerun BAG``    -- the reference recorded in the bag, run through the current controller of a
  running graph (the loop node's action; ``--controller`` picks one).  The recorded samples carry
  no derivatives, so G^-1 runs in its epsilon form.
* ``reidentify --hysteresis BAG [--frf BAG]`` -- Bouc-Wen by PSO from a bag of the 1 Hz open-loop
  experiment, and the linear model from a bag of the white-noise experiment (the identification
  node records them with ``bag_dir``).
* ``play BAG``     -- publish the bag's experiment announcement and telemetry into a running graph
  with their original sample indices, as ``ros2 bag play`` would; the monitor node then
  publishes the same metrics it published live.
* ``recover BAG``  -- a bag whose recorder was killed (no metadata.yaml, no MCAP summary): its
  complete records rewritten as a complete bag ``BAG-recovered``; prints what was recovered
  (telemetry blocks, samples, whether the sequence numbers are gapless).
"""
import argparse
import json
import sys
import time

import numpy as np

from .bags import read_telemetry

__all__ = ["analyse", "rerun", "reidentify", "play", "read_spec", "main"]


def read_spec(path):
    """The ExperimentSpec stored in a bag, as a dict (its reference spec parsed)."""
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)]) as reader:
        conns = [c for c in reader.connections if c.topic == "/piezo/experiment"]
        for conn, _, raw in reader.messages(conns):
            m = reader.deserialize(raw, conn.msgtype)
            return {"experiment_id": m.experiment_id, "controller": m.controller, "reference_json": m.reference_json,
                    "total_samples": int(m.total_samples), "sample_period_s": float(m.sample_period_s),
                    "settle_samples": int(m.settle_samples), "block_size": int(m.block_size)}
    raise ValueError("bag %s holds no /piezo/experiment message" % path)


def analyse(path, plot=None):
    """Metrics of a recorded experiment from its bag; writes an error plot when ``plot`` is a path."""
    from piezo_core.metrics import compute_metrics
    tel = read_telemetry(path)
    spec = read_spec(path)
    if not tel["complete"]:
        raise ValueError("bag %s: telemetry incomplete (%d of %d samples, sequence %s)"
                         % (path, tel["position_um"].size, tel["total_samples"], "gapped"))
    m = compute_metrics(tel["error_um"], settle_samples=spec["settle_samples"])
    out = dict(m.as_dict(), experiment_id=spec["experiment_id"], controller=spec["controller"],
               samples=int(tel["position_um"].size))
    if plot:
        plot_experiment(plot, spec["sample_period_s"], tel["reference_um"], tel["position_um"], tel["error_um"],
                        spec["settle_samples"], m, "%s (%s)" % (spec["experiment_id"], spec["controller"]))
    return out


def plot_experiment(path, sample_period_s, reference_um, position_um, error_um, settle_samples, metrics, title):
    """A PNG of one experiment: reference and position above, the error below with the end of the
    settle window marked and the metrics (a ``TrackingMetrics``) in its title."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = np.arange(np.asarray(error_um).size) * sample_period_s
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    ax[0].plot(t, reference_um, lw=0.8, label="reference")
    ax[0].plot(t, position_um, lw=0.8, label="position")
    ax[0].legend()
    ax[0].set(ylabel="um", title=title)
    ax[1].plot(t, error_um, lw=0.8)
    ax[1].axvline(settle_samples * sample_period_s, color="k", ls=":")
    ax[1].set(xlabel="time [s]", ylabel="error x - x_d [um]",
              title="e_pv %.4f um, e_rms %.4f um after the settle window" % (metrics.e_pv_um, metrics.e_rms_um))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rerun(path, controller=None, experiment_id=None, bag_path="", timeout_s=600.0, namespace=None):
    """Run the bag's recorded reference through the running graph (in ``namespace``); returns the
    action result."""
    from piezo_msgs.action import RunExperiment
    from piezo_ros.client import ActionCaller
    from piezo_ros.common import ACTION_EXPERIMENT, to_array_d
    tel = read_telemetry(path)
    spec = read_spec(path)
    caller = ActionCaller(RunExperiment, ACTION_EXPERIMENT, "piezo_replay", namespace)
    try:
        goal = RunExperiment.Goal(experiment_id=experiment_id or "rerun-%s-%d" % (spec["experiment_id"], time.time()),
                                  controller=controller or spec["controller"], reference_json='{"kind": "samples"}',
                                  samples=to_array_d(tel["reference_um"]),
                                  settle_s=spec["settle_samples"] * spec["sample_period_s"], bag_path=bag_path)
        return caller.call(goal, timeout_s)
    finally:
        caller.close()


def reidentify(hysteresis_bag, frf_bag=None, seed=0, loop_delay_samples=2):
    """Bouc-Wen (and, with ``frf_bag``, the linear model) fitted from recorded identification experiments."""
    from piezo_core.bouc_wen import BoucWen
    from piezo_ident.bouc_wen_fit import fit_bouc_wen
    from piezo_ident.frf import estimate_frf
    from piezo_ident.levy import levy_fit, second_order_parameters
    h = read_telemetry(hysteresis_bag)
    fit = fit_bouc_wen(h["u_v"], h["position_um"], seed=seed)
    out = {"bouc_wen": dict(fit.params.as_dict(), fitness=fit.fitness)}
    if frf_bag:
        f = read_telemetry(frf_bag)
        fs = 1.0 / read_spec(frf_bag)["sample_period_s"]
        w = BoucWen(fit.params, v0_v=0.0).process(f["u_v"])      # the compensated input, from the fit
        n0 = int(0.5 * fs)                                        # skip the ramp to the offset
        frf = estimate_frf(w[n0:], f["position_um"][n0:], fs, nperseg=65536)
        data = frf.band(5.0, 200.0).remove_delay((loop_delay_samples + 0.5) / fs)
        good = data.coherence >= 0.8
        lf = levy_fit(data.f_hz[good], data.H[good], 0, 2, weights=data.coherence[good], sk_iterations=10)
        f_n, zeta = second_order_parameters(lf.den)
        out["linear"] = {"num": lf.num.tolist(), "den": lf.den.tolist(), "f_n_hz": f_n, "zeta": zeta}
    return out


def message_from(decoded, cls):
    """A ``cls`` message from a message decoded with another definition of its type (rosbags): the
    fields both have, by name, nested messages alike; the others keep their defaults."""
    msg = cls()
    for name in cls.get_fields_and_field_types():
        if not hasattr(decoded, name):
            continue
        value, default = getattr(decoded, name), getattr(msg, name)
        if hasattr(default, "get_fields_and_field_types"):
            value = message_from(value, type(default))
        elif hasattr(value, "tolist"):
            value = value.tolist()
        setattr(msg, name, value)
    return msg


def play(path, node=None, rate=0.0, subscribers=1, timeout_s=20.0, wait_for_nodes=("monitor_node",),
         namespace=None):
    """Publish the bag's /piezo/experiment and /piezo/telemetry (serialized, as recorded) into the graph.

    A bag recorded with another definition of a type than the one installed (an older piezo_msgs,
    e.g. before TelemetryBlock's ``true_position_um``) is decoded with its stored definitions and
    published field by field as the installed type (the fields it lacks keep their defaults).

    Waits until the nodes ``wait_for_nodes`` subscribe to the telemetry and every telemetry
    subscriber the graph knows of -- at least ``subscribers`` -- is matched to this publisher
    (a block sent earlier would be lost to it).  ``rate`` > 0 paces the telemetry at that multiple of real time
    (0: as fast as the
    graph takes it).  Returns the number of telemetry blocks published.
    """
    from pathlib import Path
    from rosbags.highlevel import AnyReader
    from piezo_msgs.msg import ExperimentSpec, TelemetryBlock
    from piezo_ros.client import SpunNode
    from piezo_ros.common import BLOCK_QOS, SPEC_QOS, TOPIC_EXPERIMENT, TOPIC_TELEMETRY, bag_topic
    from .bags import piezo_typestore
    installed = piezo_typestore()
    own = node is None
    spun = SpunNode("piezo_replay", namespace) if own else None
    node = spun.node if own else node
    pubs = {TOPIC_EXPERIMENT: node.create_publisher(ExperimentSpec, TOPIC_EXPERIMENT, SPEC_QOS),
            TOPIC_TELEMETRY: node.create_publisher(TelemetryBlock, TOPIC_TELEMETRY, BLOCK_QOS)}
    try:
        end = time.monotonic() + timeout_s
        pub = pubs[TOPIC_TELEMETRY]
        while True:
            known = node.get_subscriptions_info_by_topic(TOPIC_TELEMETRY)
            names = {i.node_name for i in known}
            want = max(subscribers, len(known))
            spec_names = {i.node_name for i in node.get_subscriptions_info_by_topic(TOPIC_EXPERIMENT)}
            if (set(wait_for_nodes) <= names and pub.get_subscription_count() >= want
                    and set(wait_for_nodes) <= spec_names
                    and pubs[TOPIC_EXPERIMENT].get_subscription_count() >= len(spec_names)):
                break      # the announcement must reach the same nodes, or they use the wrong settle window
            if time.monotonic() > end:
                raise TimeoutError("telemetry subscribers not ready: %d of %d matched, waiting for %s"
                                   % (pub.get_subscription_count(), want, sorted(set(wait_for_nodes) - names)))
            time.sleep(0.02)
        time.sleep(0.1)
        n = 0
        with AnyReader([Path(path)]) as reader:
            classes = {bag_topic(TOPIC_EXPERIMENT): ExperimentSpec, bag_topic(TOPIC_TELEMETRY): TelemetryBlock}

            def as_installed(conn, raw):      # the bytes as recorded, or the message in today's definition
                if conn.msgdef.data == installed.generate_msgdef(conn.msgtype)[0]:
                    return bytes(raw)
                return message_from(reader.deserialize(raw, conn.msgtype), classes[conn.topic])
            period = None
            # the announcement first (latched), then the blocks: the recorder stamps messages as they
            # arrive, and blocks that came before their announcement are stamped earlier than it
            spec_conns = [c for c in reader.connections if c.topic == bag_topic(TOPIC_EXPERIMENT)]
            for conn, _, raw in reader.messages(spec_conns):
                period = reader.deserialize(raw, conn.msgtype).sample_period_s
                pubs[TOPIC_EXPERIMENT].publish(as_installed(conn, raw))
            time.sleep(0.2)
            t0 = time.monotonic()
            block_conns = [c for c in reader.connections if c.topic == bag_topic(TOPIC_TELEMETRY)]
            for conn, _, raw in reader.messages(block_conns):
                if rate > 0 and period:
                    m = reader.deserialize(raw, conn.msgtype)
                    due = t0 + m.first_sample * period / rate
                    time.sleep(max(0.0, due - time.monotonic()))
                pub.publish(as_installed(conn, raw))
                n += 1
        # a reliable writer destroyed before its samples are acknowledged drops them
        from rclpy.duration import Duration
        for p in pubs.values():
            if not p.wait_for_all_acked(Duration(seconds=timeout_s)):
                raise TimeoutError("played samples not acknowledged within %.0f s" % timeout_s)
        return n
    finally:
        for p in pubs.values():
            node.destroy_publisher(p)
        if own:
            spun.close()


def main(argv=None):
    ap = argparse.ArgumentParser(prog="piezo_replay", description="Replay recorded piezo experiments.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    a1 = sub.add_parser("analyse", help="metrics (and a plot) from a bag alone")
    a1.add_argument("bag")
    a1.add_argument("--plot", default=None, help="PNG to write")
    a2 = sub.add_parser("rerun", help="the bag's reference through the running graph's controller")
    a2.add_argument("bag")
    a2.add_argument("--controller", default=None)
    a2.add_argument("--record", default="", help="bag path for the re-run")
    a3 = sub.add_parser("reidentify", help="models from bags of identification experiments")
    a3.add_argument("--hysteresis", required=True, help="bag of the 1 Hz open-loop experiment")
    a3.add_argument("--frf", default=None, help="bag of the white-noise experiment")
    a3.add_argument("--loop-delay-samples", type=int, default=2)
    a4 = sub.add_parser("play", help="publish a bag's experiment and telemetry into a running graph")
    a4.add_argument("bag")
    a4.add_argument("--rate", type=float, default=0.0, help="x real time (0 = as fast as possible)")
    a4.add_argument("--subscribers", type=int, default=1, help="telemetry subscribers to wait for")
    a4.add_argument("--wait-for", nargs="*", default=["monitor_node"], help="nodes that must be listening")
    for a_ in (a2, a4):
        a_.add_argument("--namespace", default=None, help="the graph's namespace, e.g. /x (default: the root one)")
    a5 = sub.add_parser("recover", help="make a complete bag of one whose recorder died (kill -9, power loss)")
    a5.add_argument("bag")
    a5.add_argument("--out", default=None, help="recovered bag (default <bag>-recovered)")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "recover":
            from .bags import recover_bag
            print(json.dumps(recover_bag(a.bag, a.out), indent=1))
        elif a.cmd == "analyse":
            print(json.dumps(analyse(a.bag, a.plot), indent=1))
        elif a.cmd == "rerun":
            r = rerun(a.bag, a.controller, bag_path=a.record, namespace=a.namespace)
            print(json.dumps({"success": r.success, "message": r.message, "e_pv_um": r.metrics.e_pv_um,
                              "e_rms_um": r.metrics.e_rms_um, "n_samples": int(r.n_samples)}, indent=1))
            return 0 if r.success else 1
        elif a.cmd == "reidentify":
            print(json.dumps(reidentify(a.hysteresis, a.frf, loop_delay_samples=a.loop_delay_samples), indent=1))
        else:
            print("published %d telemetry blocks" % play(a.bag, rate=a.rate, subscribers=a.subscribers,
                                                         wait_for_nodes=tuple(a.wait_for), namespace=a.namespace))
    except (ValueError, OSError, TimeoutError) as exc:
        print("piezo_replay: %s" % exc, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
