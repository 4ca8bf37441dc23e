"""`make bench`: speed of the project's hot paths against baselines run side by side.

Rows go to ``results/bench/latest.json`` (and a timestamped copy) as DESIGN.md specifies:
``{"name", "value", "unit", "baseline", "baseline_value", "ratio", "n_samples"}`` -- every
baseline is measured in the same run, on the same machine, on the same inputs.

* kernel: the full composite loop (H^-1 G^-1 feed-forward given, notch, PI, limits, the
  paper stage with noise, quantisation, delay, creep) -- ns/sample and x real time at 20 kHz,
  against python-control's ``input_output_response`` of the same discrete closed loop and a
  plain per-sample Python loop (the test oracle ``tests/reference_impl.py``).
* PSO: the Bouc-Wen identification of the paper's case (4 parameters, 1 Hz record at 20 kHz,
  2 cycles) against pyswarms' GlobalBestPSO (same swarm, iterations and Eq. 2 fitness, the
  same compiled evaluation) and scipy's differential_evolution (same evaluation budget).
"""
import argparse
import datetime
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from piezo_core.bouc_wen import bouc_wen_fitness_many  # noqa: E402
from piezo_core.model_file import default_model_dict  # noqa: E402
from piezo_core.signals import Sine  # noqa: E402
from piezo_core.stage import SimulatedStage, load_stage_profile  # noqa: E402
from piezo_feedback.controller_config import controller_config  # noqa: E402
from piezo_feedback.kernel import ClosedLoop  # noqa: E402
from piezo_feedforward.feedforward import FeedForward  # noqa: E402
from piezo_ident.bouc_wen_fit import DEFAULT_BOUNDS, _to_theta, fit_bouc_wen  # noqa: E402
from piezo_ident.identify import IdentificationSettings, SimulatedRunner, hysteresis_excitation  # noqa: E402

FS = 20000.0


def row(name, value, unit, baseline, baseline_value, n_samples, higher_is_better=False):
    if baseline_value is None or value is None:
        ratio = None
    else:
        ratio = value / baseline_value if higher_is_better else baseline_value / value
    return {"name": name, "value": value, "unit": unit, "baseline": baseline, "baseline_value": baseline_value,
            "ratio": ratio, "n_samples": n_samples}


def best_of(fn, repeat):
    best = math.inf
    out = None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# ---- kernel ----------------------------------------------------------------------------------
def composite_inputs(n):
    m = default_model_dict()
    sig = Sine(40.0, 2.0, 6.0, duration_s=n / FS, ramp_s=0.05, fade_s=0.05)
    r, uff = FeedForward(m).compute(sig, 0, sig.n_samples)
    return m, r, uff


def bench_kernel(n, repeat, profile="paper_stage"):
    m, r, uff = composite_inputs(n)
    cfg = controller_config(m, "composite")
    stage = load_stage_profile(profile)

    def run():
        loop = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(stage))
        t = time.perf_counter()
        rec = loop.run(r, uff)
        return time.perf_counter() - t, rec
    run()  # compile / load the cache
    times = [run()[0] for _ in range(repeat)]
    return min(times), run()[1], cfg, stage, r, uff


def bench_python_loop(cfg, stage, r, uff, n):
    import reference_impl
    sos = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(stage)).notch.sos
    t = time.perf_counter()
    u, y = reference_impl.reference_closed_loop(stage, sos, cfg.pi, r[:n], uff[:n])
    return time.perf_counter() - t, y


def bench_python_control(cfg, stage, r, uff, n):
    """The same discrete closed loop as a python-control nonlinear I/O system (dt = 1/fs)."""
    import control
    import reference_impl
    sos = ClosedLoop.from_design(cfg.notches, cfg.pi, SimulatedStage(stage)).notch.sos
    ref = reference_impl.RefStage(stage)
    nx = ref.n
    nd = stage.delay_samples
    Ad, Bd = np.array(ref.Ad), np.array(ref.Bd)
    p = cfg.pi
    ns = sos.shape[0]
    # state: notch (2 ns), integral, u_prev, h, v_prev, creep, delay line (nd), x (nx), k
    i_int, i_up, i_h, i_vp, i_c = 2 * ns, 2 * ns + 1, 2 * ns + 2, 2 * ns + 3, 2 * ns + 4
    i_ring = 2 * ns + 5
    i_x = i_ring + nd
    i_k = i_x + nx
    n_states = i_k + 1

    def measure(xs):
        st = ref
        st.x = list(xs[i_x:i_x + nx])
        st.k = int(round(xs[i_k]))
        return st.measure()

    def control_step(xs, rk, uffk):
        y = measure(xs)
        e = rk - y
        z = xs[:2 * ns].reshape(ns, 2).copy()
        for i in range(ns):
            b0, b1, b2, _, a1, a2 = sos[i]
            yy = b0 * e + z[i, 0]
            z[i, 0] = b1 * e - a1 * yy + z[i, 1]
            z[i, 1] = b2 * e - a2 * yy
            e = yy
        un = uffk + p.kp * e + xs[i_int]
        u = min(max(un, p.u_min_v), p.u_max_v)
        du = p.slew_rate_v_per_s / FS
        u = min(max(u, xs[i_up] - du), xs[i_up] + du)
        clip = un - u
        integ = xs[i_int] if (clip > 0 and e > 0) or (clip < 0 and e < 0) else xs[i_int] + p.ki / FS * e
        return u, y, z, integ

    def updfcn(t, xs, us, params):
        u, y, z, integ = control_step(xs, us[0], us[1])
        out = xs.copy()
        out[:2 * ns] = z.ravel()
        out[i_int], out[i_up] = integ, u
        # stage: DAC, delay, amplifier, Bouc-Wen, creep, linear
        uq = reference_impl.quantize(u, stage.dac_range_v[0], stage.dac_range_v[1], stage.dac_bits)
        if nd:
            ud = xs[i_ring]
            out[i_ring:i_ring + nd - 1] = xs[i_ring + 1:i_ring + nd]
            out[i_ring + nd - 1] = uq
        else:
            ud = uq
        dv = stage.amp_slew_v_per_s / FS
        v = min(max(ud, xs[i_vp] - dv), xs[i_vp] + dv)
        v = min(max(v, stage.amp_range_v[0]), stage.amp_range_v[1])
        bw = stage.bouc_wen
        dV = v - xs[i_vp]
        h = xs[i_h] + bw.alpha * dV - bw.beta * abs(dV) * xs[i_h] - bw.gamma * dV * abs(xs[i_h])
        w = bw.d * v - h
        a = ref.a_creep
        c = a * xs[i_c] + (1 - a) * stage.creep_gain * w
        out[i_h], out[i_vp], out[i_c] = h, v, c
        out[i_x:i_x + nx] = Ad @ xs[i_x:i_x + nx] + Bd * (w + c)
        out[i_k] = xs[i_k] + 1
        return out

    def outfcn(t, xs, us, params):
        return np.array([measure(xs)])

    x0 = np.zeros(n_states)
    x0[i_int] = ref.vp
    x0[i_up] = ref.vp
    x0[i_vp] = ref.vp
    x0[i_c] = ref.c
    x0[i_ring:i_ring + nd] = ref.vp
    x0[i_x:i_x + nx] = ref.x
    sys_ = control.nlsys(updfcn, outfcn, inputs=2, outputs=1, states=n_states, dt=1.0 / FS)
    T = np.arange(n) / FS
    t = time.perf_counter()
    resp = control.input_output_response(sys_, T, np.vstack([r[:n], uff[:n]]), x0)
    return time.perf_counter() - t, np.asarray(resp.outputs).ravel()


# ---- PSO --------------------------------------------------------------------------------------
def bench_pso(swarm, iters, repeat):
    s = IdentificationSettings()
    v = hysteresis_excitation(s).evaluate()[0]
    y = SimulatedRunner("paper_stage").run_voltage(v)
    fit_bouc_wen(v[:2000], y[:2000], swarm_size=4, iterations=2)    # compile
    t_ours, fit = best_of(lambda: fit_bouc_wen(v, y, swarm_size=swarm, iterations=iters, seed=0,
                                               stall_iterations=0), repeat)
    lo, hi = DEFAULT_BOUNDS

    def eq2(Z):
        return bouc_wen_fitness_many(_to_theta(Z), v, y)
    import contextlib
    import logging
    import tempfile

    @contextlib.contextmanager
    def scratch_logging():
        # pyswarms' Reporter (made at import and per optimiser) configures the *root* logger with a file
        # handler on ./report.log: do both in a scratch directory, then give the root logger back its
        # handlers and level
        root = logging.getLogger()
        handlers, level = list(root.handlers), root.level
        try:
            with tempfile.TemporaryDirectory() as scratch, contextlib.chdir(scratch):
                yield
        finally:
            for h in root.handlers:
                if h not in handlers:
                    h.close()
            root.handlers[:] = handlers
            root.setLevel(level)
    with scratch_logging():
        from pyswarms.single import GlobalBestPSO
    logging.getLogger("pyswarms").setLevel(logging.ERROR)

    def run_ps(n_iter):
        np.random.seed(0)                   # before the optimiser, which draws its initial swarm
        with scratch_logging():
            opt = GlobalBestPSO(n_particles=swarm, dimensions=4, options={"c1": 2.0, "c2": 2.0, "w": 0.65},
                                bounds=(lo, hi))
        cost, pos = opt.optimize(eq2, iters=n_iter, verbose=False)
        return cost, opt.cost_history
    t_ps, (cost_ps, hist_ps) = best_of(lambda: run_ps(iters), 1)
    # iterations pyswarms needs to reach our fitness (capped at 20x the budget)
    t_ps_long, (cost_long, hist_long) = best_of(lambda: run_ps(20 * iters), 1)
    reached = np.nonzero(np.asarray(hist_long) <= fit.fitness)[0]
    if reached.size:
        t_to_ours = t_ps_long * (reached[0] + 1) / len(hist_long)
        what = "pyswarms time to reach the same fitness (iteration %d)" % (reached[0] + 1)
    else:   # not reached: the whole long run's time is a lower bound of the speed-up
        t_to_ours = t_ps_long
        what = ("pyswarms did not reach the same fitness in %d iterations (best %.5f): its time for them, "
                "a lower bound" % (20 * iters, float(min(hist_long))))
    import scipy.optimize
    popsize = max(1, swarm // 4)

    def run_de():
        return scipy.optimize.differential_evolution(lambda Z: eq2(np.asarray(Z).T), list(zip(lo, hi)),
                                                     maxiter=iters, popsize=popsize, seed=0, polish=False,
                                                     vectorized=True, tol=0, updating="deferred")
    t_de, de = best_of(run_de, 1)
    n = v.size
    return [
        row("pso_bouc_wen_identification_time", t_ours, "s", "pyswarms GlobalBestPSO, same swarm/iterations/fitness",
            t_ps, n),
        row("pso_bouc_wen_fitness", fit.fitness, "fraction (Eq. 2)", "pyswarms GlobalBestPSO fitness, same budget",
            float(cost_ps), n),
        row("pso_time_to_our_fitness", t_ours, "s", what, t_to_ours, n),
        row("pso_vs_differential_evolution_time", t_ours, "s", "scipy differential_evolution, same evaluations",
            t_de, n),
        row("pso_vs_differential_evolution_fitness", fit.fitness, "fraction (Eq. 2)",
            "scipy differential_evolution fitness, same evaluations", float(de.fun), n),
        row("pso_swarm_size", float(swarm), "particles", None, None, n),
        row("pso_iterations", float(iters), "iterations", None, None, n),
    ]


# ---- the graph ------------------------------------------------------------------------------
def _graph_experiments(graph, overrides, refs, exp_id, log_dir, bag_dir=None):
    """Run experiments one after another on one launched graph.

    Returns a list of (result, wall seconds, telemetry read back from the bag or None)."""
    from piezo_bringup.bags import read_telemetry
    from piezo_bringup.launcher import Launcher
    from piezo_msgs.action import RunExperiment
    from piezo_ros.client import ActionCaller
    la = Launcher(log_dir=log_dir)
    la.start_graph(graph, overrides)
    caller = None
    out = []
    try:
        la.wait_ready(60)
        caller = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_bench")
        for i, (ref, settle_s) in enumerate(refs):
            eid = "%s-%d" % (exp_id, i)
            bag = os.path.join(bag_dir, eid) if bag_dir else ""
            goal = RunExperiment.Goal(experiment_id=eid, controller="composite", reference_json=json.dumps(ref),
                                      settle_s=settle_s, bag_path=bag)
            t = time.perf_counter()
            res = caller.call(goal, 600)
            wall = time.perf_counter() - t
            tel = None
            if bag:
                end = time.monotonic() + 60
                while not os.path.exists(os.path.join(bag, "metadata.yaml")) and time.monotonic() < end:
                    time.sleep(0.05)
                tel = read_telemetry(bag)
            out.append((res, wall, tel))
    finally:
        if caller is not None:
            caller.close()
        la.stop(check=False)
    return out


def bench_graph(tmp, repeat=3):
    """Multi-process graph in simulation (reference, feed-forward, loop, monitor, recorder processes,
    full telemetry recorded) as x real time; the bridge run against the emulator process.

    The first experiment after start-up also waits for DDS to finish matching endpoints (about
    2 s here); it is reported on its own row, and the speed row is the median of ``repeat``
    experiments that follow it."""
    rows = []
    sim_s = 20.0
    ref = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": sim_s,
           "ramp_s": 0.2, "fade_s": 0.1}
    runs = _graph_experiments("multi", {"ident_node": {"model_path": os.path.join(tmp, "m.yaml")}},
                              [(ref, 0.5)] * (1 + repeat), "bench-graph", os.path.join(tmp, "graph"),
                              os.path.join(tmp, "bags"))
    n = int(sim_s * FS)
    lost = sum(n - (tel["position_um"].size if tel is not None else 0) + (0 if res.success else n)
               for res, _, tel in runs)
    walls = [w for _, w, _ in runs[1:]]
    rows.append(row("graph_multiprocess_x_realtime", sim_s / float(np.median(walls)),
                    "x real time (sim, 5 processes, recorded; median of %d)" % len(walls),
                    "real time (1.0)", 1.0, n, higher_is_better=True))
    rows.append(row("graph_first_experiment_x_realtime", sim_s / runs[0][1],
                    "x real time (the first experiment after start-up)", "real time (1.0)", 1.0, n,
                    higher_is_better=True))
    rows.append(row("graph_lost_samples", float(lost), "samples missing in the bags (%d experiments)" % len(runs),
                    None, None, n * len(runs)))
    bsec = 10.5
    bref = dict(ref, duration_s=bsec)
    res_b, wall_b, _ = _graph_experiments("bridge", {"target_emulator": {"port": 47990},
                                                     "loop_node": {"bridge_port": 47990}},
                                          [(bref, 0.5)], "bench-bridge", os.path.join(tmp, "bridge"))[0]
    nb = int(bsec * FS)
    rows.append(row("bridge_lost_frames", float(res_b.lost_blocks if res_b.success else -1), "telemetry frames lost",
                    None, None, nb))
    import re
    late = re.search(r"(\d+) late samples", res_b.message)
    rows.append(row("bridge_late_samples", float(late.group(1)) if late else -1.0, "samples the target lacked in time",
                    None, None, nb))
    rows.append(row("bridge_realtime_pacing", bsec / wall_b, "x real time (must be ~1: the target is paced)",
                    "real time (1.0)", 1.0, nb, higher_is_better=True))
    return rows


def udp_receive_buffer_errors():
    """The machine's count of UDP datagrams dropped because a socket's receive buffer was full
    (/proc/net/snmp ``Udp: RcvbufErrors``; every process on the machine counts)."""
    with open("/proc/net/snmp") as f:
        udp = [line.split() for line in f if line.startswith("Udp:")]
    return int(udp[1][udp[0].index("RcvbufErrors")])


def bench_shutdowns(tmp, n):
    """SIGINT to the whole multi-process graph in the middle of an experiment, ``n`` times (what
    Ctrl-C on a launch does under load): every process must exit 0 and the goal must be answered."""
    import threading
    from piezo_bringup.launcher import Launcher
    from piezo_msgs.action import RunExperiment
    from piezo_ros.client import PROBE_EVERY_S, ActionCaller
    bad, unanswered, asked_again, hung = 0, 0, {}, 0
    # 600 s of stage time: never over before the SIGINT
    ref = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 600.0}
    drops_before = udp_receive_buffer_errors()
    for i in range(n):
        la = Launcher(log_dir=os.path.join(tmp, "shutdown-%d" % i))
        la.start_graph("multi", {})
        la.wait_ready(60)
        caller = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_bench")
        out = {}
        running = threading.Event()          # the first feedback: the experiment runs

        def go():
            try:
                out["r"] = caller.call(RunExperiment.Goal(experiment_id="stop-%d" % i, controller="composite",
                                                          reference_json=json.dumps(ref), settle_s=0.5), 60,
                                       feedback=lambda fb: running.set())
            except Exception as exc:         # noqa: BLE001 -- counted
                out["r"] = exc
        th = threading.Thread(target=go, daemon=True)
        th.start()
        running.wait(60)                     # SIGINT in the middle of the experiment, at a point that varies
        time.sleep(0.05 + 0.37 * (i % 5))
        codes = la.stop(check=False)
        th.join(30)
        caller.close()
        asked_again = {k: asked_again.get(k, 0) + v for k, v in caller.asked_again.items()}
        bad += any(c != 0 for c in codes.values())
        hung += len(la.teardown_hung)
        r = out.get("r")
        answered = hasattr(r, "success")
        unanswered += not answered
        print("bench: shutdown %d/%d: exit codes %s; DDS teardowns hung %s; asked again %s; UDP receive-buffer "
              "drops so far %d; goal: %s" % (i + 1, n, codes, la.teardown_hung or "none", caller.asked_again,
                                             udp_receive_buffer_errors() - drops_before,
                                             getattr(r, "message", repr(r))), flush=True)
    drops = udp_receive_buffer_errors() - drops_before
    return [row("graph_sigint_unclean_exits", float(bad), "graphs with a process exiting non-zero (of %d)" % n,
                None, None, None),
            row("graph_sigint_teardown_hangs", float(hung),
                "processes whose DDS teardown hung and that exited by their guard (of %d graphs of 7)" % n,
                None, None, None),
            row("graph_sigint_unanswered_goals", float(unanswered), "goals left without a result (of %d)" % n,
                None, None, None),
            row("graph_sigint_result_probes_sent_again", float(asked_again.get("probe", 0)),
                "result probes not answered in %.1f s, sent again (%d fresh clients)" % (PROBE_EVERY_S, n),
                None, None, None),
            row("graph_sigint_results_asked_again", float(asked_again.get("result", 0)),
                "results asked again: the goal was over, its result had not come (of %d)" % n, None, None, None),
            row("graph_sigint_udp_receive_buffer_drops", float(drops),
                "UDP datagrams dropped at a full receive buffer meanwhile (the machine's RcvbufErrors; DDS runs over "
                "UDP on loopback)", None, None, None)]


def bench_ilc(tmp, trials=10):
    """Iterative learning through the graph (learning node -> loop node, every trial recorded) for a
    1 s scan reference on a stage the model does not describe, against the same learning in process
    (LoopTrialRunner, no ROS, no bags): trials per second, and the time until the error is within
    10 % of the best."""
    from piezo_bringup.session import Session
    from piezo_feedback.ilc import IlcSettings, IterativeLearning, LoopTrialRunner
    from piezo_feedback.runner import LoopRunner, SimulatedPlant
    ref = {"kind": "raster", "frequency_hz": 50.0, "amplitude": 2.0, "offset": 6.0, "duration_s": 1.0,
           "ramp_s": 0.1, "fade_s": 0.05}
    settle = 0.4

    def converged(errs, per_trial_s):
        best = min(errs)
        k = next(i for i, e in enumerate(errs) if e <= 1.1 * best)
        return (k + 1) * per_trial_s
    with Session("sim", params={"loop_node": {"stage_profile": "play_hysteresis"},
                                "learning_node": {"correction_dir": os.path.join(tmp, "learned"),
                                                  "stop_at_floor": 0.0}},     # every trial, as in process
                 log_dir=os.path.join(tmp, "ilc-logs"), progress=False) as s:
        t = time.perf_counter()
        res = s.learn(ref, "composite", trials=trials, settle_s=settle, bag_prefix=os.path.join(tmp, "ilc", "t"))
        wall = time.perf_counter() - t
    m = default_model_dict()
    t = time.perf_counter()
    inproc = IterativeLearning(m, "composite", json.dumps(ref), settle, IlcSettings(trials=trials)).run(
        LoopTrialRunner(LoopRunner(SimulatedPlant("play_hysteresis"), m)))
    wall_in = time.perf_counter() - t
    n = trials + 1
    errs = list(res.e_rms_um)
    return [row("ilc_graph_trials_per_s", n / wall, "trials/s (1 s raster, recorded)", "in-process trials/s",
                n / wall_in, n, higher_is_better=True),
            row("ilc_graph_time_to_converge_s", converged(errs, wall / n), "s to within 10 % of the best e_rms",
                "in process", converged([x.e_rms_um for x in inproc.trials], wall_in / n), n),
            row("ilc_graph_e_rms_first_last_um", errs[-1], "um (last trial)", "trial 0 (composite alone)", errs[0], n)]


def bench_campaign(tmp):
    """`make run` as a user runs it, everything included, against the 2-minute goal."""
    import subprocess
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "piezo_bringup.campaign", "--out", os.path.join(tmp, "campaign")],
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        print(p.stdout[-2000:], p.stderr[-2000:])
    return [row("campaign_wall_time", wall if p.returncode == 0 else None, "s (the whole make run job)",
                "goal: 2 minutes", 120.0, None)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=20000, help="samples per kernel run (default 1 s at 20 kHz)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--swarm", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=80)
    ap.add_argument("--out", default=os.path.join(HERE, "..", "results", "bench"))
    ap.add_argument("--skip-graph", action="store_true", help="skip the ROS graph and bridge rows")
    ap.add_argument("--skip-campaign", action="store_true", help="skip the campaign row")
    ap.add_argument("--shutdowns", type=int, default=50, help="SIGINTs to the graph mid-experiment (0: skip)")
    a = ap.parse_args(argv)
    n = a.samples
    rows = []
    print("bench: kernel, %d samples" % n, flush=True)
    t_k, rec, cfg, stage, r, uff = bench_kernel(max(n, 200000), a.repeat)
    ns_k = t_k / max(n, 200000) * 1e9
    print("bench: plain Python loop", flush=True)
    t_py, y_py = bench_python_loop(cfg, stage, r, uff, n)
    print("bench: python-control input_output_response", flush=True)
    t_pc, y_pc = bench_python_control(cfg, stage, r, uff, n)
    # the three implementations must agree before their speeds mean anything
    agree_py = float(np.max(np.abs(y_py - rec.position_um[:n])))
    agree_pc = float(np.max(np.abs(y_pc - rec.position_um[:n])))
    ns_py = t_py / n * 1e9
    ns_pc = t_pc / n * 1e9
    rt = 1e9 / FS
    rows += [
        row("kernel_composite_ns_per_sample", ns_k, "ns/sample", "python-control input_output_response", ns_pc, n),
        row("kernel_composite_vs_python_loop", ns_k, "ns/sample", "plain per-sample Python loop", ns_py, n),
        row("kernel_composite_x_realtime", rt / ns_k, "x real time at 20 kHz", "python-control x real time",
            rt / ns_pc, n, higher_is_better=True),
        row("kernel_composite_samples_per_s", 1e9 / ns_k, "samples/s", "plain Python loop samples/s", 1e9 / ns_py, n,
            higher_is_better=True),
        row("kernel_agreement_python_loop_um", agree_py, "um (max |y_kernel - y_python|)", None, None, n),
        row("kernel_agreement_python_control_um", agree_pc, "um (max |y_kernel - y_python_control|)", None, None, n),
    ]
    t_r = bench_kernel(max(n, 200000), a.repeat, "realistic")[0]
    rows.append(row("kernel_composite_realistic_ns_per_sample", t_r / max(n, 200000) * 1e9,
                    "ns/sample (play hysteresis x8, rate dependence, 3 modes)", "the same kernel on paper_stage", ns_k,
                    max(n, 200000)))
    print("bench: PSO identification", flush=True)
    rows += bench_pso(a.swarm, a.iterations, 3)
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        if not a.skip_graph:
            print("bench: multi-process graph (20 s simulated, recorded) and bridge (10.5 s real time)", flush=True)
            rows += bench_graph(tmp)
        if not a.skip_graph and a.shutdowns > 0:
            print("bench: %d graph shutdowns (SIGINT) in the middle of experiments" % a.shutdowns, flush=True)
            rows += bench_shutdowns(tmp, a.shutdowns)
        if not a.skip_graph:
            print("bench: iterative learning through the graph (11 trials of a 1 s raster)", flush=True)
            rows += bench_ilc(tmp)
        if not a.skip_campaign:
            print("bench: campaign (make run)", flush=True)
            rows += bench_campaign(tmp)
    os.makedirs(a.out, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    doc = json.dumps(rows, indent=1)
    for name in ("latest.json", "bench-%s.json" % stamp):
        with open(os.path.join(a.out, name), "w") as f:
            f.write(doc + "\n")
    w = max(len(r_["name"]) for r_ in rows)
    for r_ in rows:
        ratio = "" if r_["ratio"] is None else "ratio %8.1f" % r_["ratio"]
        base = "" if r_["baseline_value"] is None else "(baseline %.4g)" % r_["baseline_value"]
        val = "%12.5g" % r_["value"] if r_["value"] is not None else "%12s" % "failed"
        print("%-*s %s %-22s %-24s %s" % (w, r_["name"], val, r_["unit"][:22], base, ratio))
    print("bench: wrote %s" % os.path.join(a.out, "latest.json"))


if __name__ == "__main__":
    main()
