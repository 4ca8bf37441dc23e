"""`make soak`: endurance of the node graph, in the bench's row format (``results/bench/soak.json``).

Three runs, each on a freshly launched graph, every node process watched once a second
(resident memory, open file descriptors, threads from ``/proc``):

* ``bridge_10min``: the bridge graph (target emulator, loop node, monitor, recorder) in real time,
  one recorded composite experiment of ``--bridge-s`` (600 s) at 20 kHz: lost telemetry frames,
  late samples (the target's underruns) and frames dropped must all be 0.
* ``bridge_long`` (only when asked for, ``--only bridge_long``): the same for ``--bridge-long-s``
  (7200 s: two hours of an authenticated bridge in real time).
* ``sim_1h``: the simulated graph, one recorded composite experiment of ``--hour-s`` (3600 s) of
  stage time: every telemetry block in the bag, the metrics complete, and each node's peak memory
  within ``PEAK_BOUND_MB`` of its idle memory (measured after a warm-up experiment).
* ``sim_1000``: ``--experiments`` (1000) consecutive recorded 0.4 s experiments through the
  simulated graph: all succeed, every bag closed.

For each run and node: growth of resident memory (the maximum over each tenth), descriptors and
threads (the minimum over each tenth: what stays open between experiments, an open bag or a running
experiment's thread is not a leak) from the first tenth of the run to the last, each against its
stated bound.  A run of one long experiment is compared over the experiment's steady part (its
first to its last progress feedback, so both tenths hold its bag and its threads), and its nodes'
descriptors and threads idle after it against idle before it (bound 0: what it opened is
released; so too after the many experiments of ``sim_1000``, each run after a warm-up
experiment).  A descriptor or thread bound exceeded names what was opened (thread names, descriptor
targets, taken with every sample) and when.  ``--logs DIR`` keeps the nodes' logs.  Exit
code 1 if a bound is exceeded or an experiment failed.
"""
import argparse
import datetime
import json
import os
import re
import sys
import tempfile
import threading
import time

import yaml

HERE = os.path.dirname(os.path.abspath(__file__))

PEAK_BOUND_MB = 100.0           # one long experiment: a node's peak above its idle memory
RSS_GROWTH_BOUND_MB = 25.0      # first tenth -> last tenth of a run
FD_GROWTH_BOUND = 0
THREAD_GROWTH_BOUND = 0
SINE = {"kind": "sine", "frequency_hz": 40.0, "amplitude": 2.0, "offset": 6.0, "ramp_s": 0.2, "fade_s": 0.1}


def row(name, value, unit, bound, n_samples=None):
    """A bench row whose baseline is the bound the value must stay under (ratio = bound / value)."""
    ratio = None if value is None or not value or bound is None else bound / value
    return {"name": name, "value": value, "unit": unit, "baseline": None if bound is None else "bound",
            "baseline_value": bound, "ratio": ratio, "n_samples": n_samples}


def proc_names(pid):
    """(thread names, descriptor targets) of process ``pid``, each a sorted list, or None once it is
    gone: what a count is made of (Fast DDS names its threads ``dds.*``; Python threads carry the
    process's name; sockets and pipes are named by their kind)."""
    threads, fds = [], []
    try:
        for tid in os.listdir("/proc/%d/task" % pid):
            try:
                with open("/proc/%d/task/%s/comm" % (pid, tid)) as f:
                    threads.append(f.read().strip())
            except (FileNotFoundError, ProcessLookupError):
                pass                             # the thread ended meanwhile
        for fd in os.listdir("/proc/%d/fd" % pid):
            try:
                target = os.readlink("/proc/%d/fd/%s" % (pid, fd))
            except (FileNotFoundError, ProcessLookupError):
                continue
            # a socket's or pipe's inode tells nothing across samples: its kind does
            fds.append(re.sub(r"^(socket|pipe):\[\d+\]$", r"\1", target))
    except (FileNotFoundError, ProcessLookupError):
        return None
    return sorted(threads), sorted(fds)


def name_change(before, after):
    """'+a, +b, -c' of two sorted name lists (a multiset difference), '' if none."""
    from collections import Counter
    b, a = Counter(before), Counter(after)
    return ", ".join(["+" + n for n in sorted((a - b).elements())] + ["-" + n for n in sorted((b - a).elements())])


def proc_stats(pid):
    """(resident MB, open descriptors, threads) of process ``pid``, or None once it is gone."""
    try:
        with open("/proc/%d/status" % pid) as f:
            st = dict(line.split(":", 1) for line in f if ":" in line)
        fds = len(os.listdir("/proc/%d/fd" % pid))
    except (FileNotFoundError, ProcessLookupError):
        return None
    if "VmRSS" not in st:                    # exited, not yet reaped
        return None
    return int(st["VmRSS"].split()[0]) / 1024.0, fds, int(st["Threads"])


class Watch:
    """Samples every process of a launcher once per ``period_s`` in a thread of its own.

    The names of its threads and descriptors (:func:`proc_names`) are taken with every sample and
    kept with their time in :attr:`snaps` whenever they changed: a bound exceeded then says what
    was opened, and when (a descriptor opened and closed between two samples is not seen)."""

    def __init__(self, procs, period_s=1.0):
        self.pids = {name: p.pid for name, p in procs.items()}
        self.samples = {name: [] for name in self.pids}        # (t, rss_mb, fds, threads)
        t = time.monotonic()
        self.snaps = {name: [(t,) + (proc_names(pid) or ([], []))] for name, pid in self.pids.items()}
        self.period_s = period_s
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            t = time.monotonic()
            for name, pid in self.pids.items():
                s = proc_stats(pid)
                if s is None:
                    continue
                now = proc_names(pid)            # kept before the sample: whoever sees it sees these
                if now is not None and now != self.snaps[name][-1][1:]:
                    self.snaps[name].append((t,) + now)
                self.samples[name].append((t,) + s)
            self.stop.wait(self.period_s)

    def names_at(self, name, t):
        """(thread names, descriptor targets) of ``name`` as last taken at or before ``t``."""
        snap = self.snaps[name][0]
        for s in self.snaps[name]:
            if s[0] > t:
                break
            snap = s
        return snap[1:]

    def what_changed(self, name, ta, tb, kind):
        """The names of ``kind`` ("threads" or "descriptors") at ``tb`` against those at ``ta``:
        '+a, -b', and when each name added was first seen after ``ta``."""
        i = {"threads": 1, "descriptors": 2}[kind]
        a, b = self.names_at(name, ta)[i - 1], self.names_at(name, tb)[i - 1]
        diff = name_change(a, b)
        if not diff:
            return ""
        when = []
        for added in dict.fromkeys(d[1:] for d in diff.split(", ") if d.startswith("+")):
            t = next((s[0] for s in self.snaps[name] if ta < s[0] <= tb
                      and s[i].count(added) > a.count(added)), None)
            if t is not None:
                when.append("%s first at +%.0f s" % (added, t - ta))
        return diff + (" (%s)" % "; ".join(when) if when else "")

    def change_log(self, t0):
        """Every change of names taken, a line each: seconds from ``t0``, node, '+a, -b'."""
        lines = []
        for name, snaps in self.snaps.items():
            for a, b in zip(snaps, snaps[1:]):
                diff = "; ".join(d for d in (name_change(a[1], b[1]), name_change(a[2], b[2])) if d)
                if diff:
                    lines.append((b[0] - t0, name, diff))
        return "".join("%9.1f %s %s\n" % ln for ln in sorted(lines))

    def now(self, name):
        return self.samples[name][-1][1:] if self.samples[name] else (float("nan"),) * 3

    def window(self, name, t0, t1):
        return [s for s in self.samples[name] if t0 <= s[0] <= t1]

    def close(self):
        self.stop.set()
        self.thread.join(5)


def growth_rows(run, watch, t0, t1, rows, failures):
    """First tenth -> last tenth of [t0, t1] for every node: RSS (max of each tenth), descriptors and
    threads (min of each tenth)."""
    span = t1 - t0
    for name in watch.pids:
        w = watch.window(name, t0, t1)
        first = [s for s in w if s[0] <= t0 + span / 10]
        last = [s for s in w if s[0] >= t1 - span / 10]
        if not first or not last:
            failures.append("%s %s: no samples of the run" % (run, name))
            continue
        for i, (what, unit, bound, pick) in enumerate((("rss_growth_mb", "MB", RSS_GROWTH_BOUND_MB, max),
                                                       ("fd_growth", "descriptors", FD_GROWTH_BOUND, min),
                                                       ("thread_growth", "threads", THREAD_GROWTH_BOUND, min)),
                                                      start=1):
            sa, sb = pick(first, key=lambda s: s[i]), pick(last, key=lambda s: s[i])
            a, b = sa[i], sb[i]
            g = b - a
            rows.append(row("soak_%s_%s_%s" % (run, name, what), g, "%s, %s of the last tenth - %s of the first "
                            "(%.4g -> %.4g)" % (unit, pick.__name__, pick.__name__, a, b), bound))
            if g > bound:
                seen = watch.what_changed(name, sa[0], sb[0], unit) if i > 1 else ""
                failures.append("%s %s: %s %.4g > bound %g%s" % (run, name, what, g, bound,
                                                                 "; names: %s" % seen if seen else ""))


class Runner:
    """One launched graph, its watch, an action caller with progress on stderr."""

    def __init__(self, graph, overrides, log_dir):
        from piezo_bringup.launcher import Launcher
        from piezo_msgs.action import RunExperiment
        from piezo_ros.client import ActionCaller
        self.Goal = RunExperiment.Goal
        self.la = Launcher(log_dir=log_dir)
        try:
            self.la.start_graph(graph, overrides)
            self.la.wait_ready(90)
        except BaseException:
            self.la.stop(check=False)           # nothing left running
            raise
        self.watch = Watch(self.la.procs)
        self.caller = ActionCaller(RunExperiment, "/piezo/run_experiment", "piezo_soak")
        self._last_print = 0.0
        self.feedback_span = None           # (first, last) feedback of the last run, monotonic s

    def run(self, eid, ref, bag, timeout_s, settle_s=0.5, progress=True):
        self.feedback_span = None

        def fb(msg):
            f = msg.feedback
            now = time.monotonic()
            self.feedback_span = (self.feedback_span or (now,))[:1] + (now,)
            if progress and now - self._last_print > 10.0:
                self._last_print = now
                mem = ", ".join("%s %.0f MB" % (n, self.watch.now(n)[0]) for n in self.watch.pids)
                pct = 100.0 * f.samples_done / max(f.samples_total, 1)
                print("soak: %s %5.1f %% (%d of %d samples); %s" % (eid, pct, f.samples_done, f.samples_total, mem),
                      file=sys.stderr, flush=True)
        goal = self.Goal(experiment_id=eid, controller="composite", reference_json=json.dumps(ref),
                         settle_s=settle_s, bag_path=bag or "")
        return self.caller.call(goal, timeout_s, feedback=fb)

    def close(self):
        self.watch.close()
        try:
            return self.la.stop(check=False)     # first: nothing of the graph is left running
        finally:
            self.caller.close()


def wait_bag(bag, timeout_s=120.0):
    meta = os.path.join(bag, "metadata.yaml")
    end = time.monotonic() + timeout_s
    while not os.path.exists(meta) and time.monotonic() < end:
        time.sleep(0.1)
    if not os.path.exists(meta):
        return None
    with open(meta) as f:
        info = yaml.safe_load(f)["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}


def telemetry_blocks(samples, block=1000):
    return -(-samples // block)


def log_dir(tmp, logs, run):
    return os.path.join(logs, run) if logs else os.path.join(tmp, run, "logs")


def soak_long(run, graph, overrides, seconds, tmp, rows, failures, peak_bound=None, logs=None):
    """One experiment of ``seconds``, recorded; peak memory above idle (after a warm-up experiment)."""
    r = Runner(graph, overrides, log_dir(tmp, logs, run))
    codes = {}
    try:
        warm = r.run(run + "-warm", dict(SINE, duration_s=1.0), os.path.join(tmp, run, "warm"), 60, progress=False)
        if not warm.success:
            failures.append("%s: warm-up experiment failed: %s" % (run, warm.message))
        wait_bag(os.path.join(tmp, run, "warm"))
        t_idle, idle_counts = idle_point(r.watch)
        idle = {n: c[0] for n, c in idle_counts.items()}
        bag = os.path.join(tmp, run, "bag")
        t0 = time.monotonic()
        res = r.run(run, dict(SINE, duration_s=seconds), bag, seconds * 2 + 600)
        t1 = time.monotonic()
        counts = wait_bag(bag, 600) or {}
        t_after, after = idle_point(r.watch)
    finally:
        codes = r.close()
    n = int(seconds * 20000)
    if not res.success:
        failures.append("%s: %s" % (run, res.message))
    print("soak: %s: %s (%.0f s wall, %.3g x real time)" % (run, res.message, t1 - t0, seconds / (t1 - t0)),
          file=sys.stderr, flush=True)
    rows.append(row("soak_%s_x_realtime" % run, seconds / (t1 - t0), "x real time (%g s of stage time)" % seconds,
                    None, n))
    rows.append(row("soak_%s_lost_blocks" % run, float(res.lost_blocks), "telemetry blocks/frames lost", 0.0, n))
    in_bag = counts.get("/piezo/telemetry", 0)
    rows.append(row("soak_%s_blocks_missing_in_bag" % run, float(telemetry_blocks(n) - in_bag),
                    "telemetry blocks missing in the bag (of %d)" % telemetry_blocks(n), 0.0, n))
    if res.lost_blocks or in_bag != telemetry_blocks(n):
        failures.append("%s: %d lost, %d of %d blocks in the bag" % (run, res.lost_blocks, in_bag,
                                                                     telemetry_blocks(n)))
    if "bridge" in res.message:
        import re
        for what in ("lost", "late samples", "dropped here", "dropped by the target"):
            m = re.search(r"(\d+) %s" % what, res.message)
            v = float(m.group(1)) if m else -1.0
            rows.append(row("soak_%s_%s" % (run, what.replace(" ", "_")), v, "(of the run)", 0.0, n))
            if v != 0:
                failures.append("%s: %s = %g" % (run, what, v))
    # Descriptors and threads over the experiment's steady part: from its first progress feedback
    # (its bag, its worker and courier threads are open by then) to its last.  A window from the
    # goal to the result took the experiment's own start in its first tenth and not its end in the
    # last: one bag and one thread "more" at the end (the first two-hour run).  Whether they are
    # released is the idle rows' question.
    span = r.feedback_span
    g0, g1 = (span[0] + 2 * r.watch.period_s, span[1] - 2 * r.watch.period_s) if span else (t0, t0)
    for name in r.watch.pids:
        peak = max(s[1] for s in r.watch.window(name, t0, t1))
        rows.append(row("soak_%s_%s_peak_above_idle_mb" % (run, name), peak - idle[name],
                        "MB (idle %.0f MB, peak %.0f MB)" % (idle[name], peak), peak_bound, n))
        if peak_bound is not None and peak - idle[name] > peak_bound:
            failures.append("%s %s: peak %.0f MB above idle > %g" % (run, name, peak - idle[name], peak_bound))
    if g1 - g0 >= 20 * r.watch.period_s:         # two samples a tenth at least
        growth_rows(run, r.watch, g0, g1, rows, failures)
    else:
        print("soak: %s: a steady part of %.0f s is too short to compare its tenths: idle rows only"
              % (run, max(g1 - g0, 0.0)), file=sys.stderr, flush=True)
    idle_rows(run, r.watch, (t_idle, idle_counts), (t_after, after), rows, failures)
    keep_names(r.watch, t0, logs, run)
    if any(c != 0 for c in codes.values()):
        failures.append("%s: exit codes %s" % (run, codes))


def idle_point(watch):
    """(now, {node: (rss, descriptors, threads)}) of an idle graph (3 s after its last work)."""
    time.sleep(3.0)
    return time.monotonic(), {n: watch.now(n) for n in watch.pids}


def idle_rows(run, watch, before, after, rows, failures):
    """Descriptors and threads of every node idle after the run against idle before it (bound 0:
    what the run opened is released), naming what stayed open."""
    (ta, a), (tb, b) = before, after
    for name in watch.pids:
        for i, what in ((1, "descriptors"), (2, "threads")):
            g = b[name][i] - a[name][i]
            rows.append(row("soak_%s_%s_idle_%s_growth" % (run, name, what), g, "%s idle after the run - idle "
                            "before it (%d -> %d)" % (what, a[name][i], b[name][i]), 0.0))
            if g > 0:
                seen = watch.what_changed(name, ta, tb, what)
                failures.append("%s %s: %g %s more idle after the run than before%s" % (
                    run, name, g, what, "; names: %s" % seen if seen else ""))


def keep_names(watch, t0, logs, run):
    """With ``--logs``: every change of thread and descriptor names, next to the logs."""
    if logs:
        with open(os.path.join(logs, run, "names.txt"), "w") as f:
            f.write("# seconds from the start of the run, node, names added (+) and gone (-)\n")
            f.write(watch.change_log(t0))


def soak_many(run, count, tmp, rows, failures, logs=None):
    r = Runner("sim", {}, log_dir(tmp, logs, run))
    bad = []
    try:
        warm = r.run(run + "-warm", dict(SINE, duration_s=0.4), os.path.join(tmp, run, "warm"), 120, settle_s=0.1,
                     progress=False)
        if not warm.success or wait_bag(os.path.join(tmp, run, "warm"), 30) is None:
            failures.append("%s: warm-up experiment failed: %s" % (run, warm.message))
        before = idle_point(r.watch)
        t0 = time.monotonic()
        for i in range(count):
            bag = os.path.join(tmp, run, "bags", "e%04d" % i)
            res = r.run("%s-%04d" % (run, i), dict(SINE, duration_s=0.4), bag, 120, settle_s=0.1, progress=False)
            if not res.success:
                bad.append("%d: %s" % (i, res.message))
            if (i + 1) % 50 == 0:
                mem = ", ".join("%s %.0f MB/%d fd/%d thr" % ((n,) + tuple(r.watch.now(n))) for n in r.watch.pids)
                print("soak: %s %d of %d; %s" % (run, i + 1, count, mem), file=sys.stderr, flush=True)
        t1 = time.monotonic()
        closed = sum(wait_bag(os.path.join(tmp, run, "bags", "e%04d" % i), 30) is not None for i in range(count))
        after = idle_point(r.watch)
    finally:
        codes = r.close()
    rows.append(row("soak_%s_experiments_per_s" % run, count / (t1 - t0), "experiments/s (0.4 s each, recorded)",
                    None, None))
    rows.append(row("soak_%s_failed" % run, float(len(bad)), "experiments not succeeded (of %d)" % count, 0.0))
    rows.append(row("soak_%s_bags_not_closed" % run, float(count - closed), "bags without metadata (of %d)" % count,
                    0.0))
    if bad or closed != count:
        failures.append("%s: %d failed (%s), %d bags not closed" % (run, len(bad), "; ".join(bad[:3]), count - closed))
    growth_rows(run, r.watch, t0, t1, rows, failures)
    idle_rows(run, r.watch, before, after, rows, failures)
    keep_names(r.watch, t0, logs, run)
    if any(c != 0 for c in codes.values()):
        failures.append("%s: exit codes %s" % (run, codes))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", action="append", choices=("bridge_10min", "bridge_long", "sim_1h", "sim_1000"),
                    help="run only these (repeatable; default bridge_10min, sim_1h and sim_1000)")
    ap.add_argument("--bridge-s", type=float, default=600.0)
    ap.add_argument("--bridge-long-s", type=float, default=7200.0)
    ap.add_argument("--hour-s", type=float, default=3600.0)
    ap.add_argument("--experiments", type=int, default=1000)
    ap.add_argument("--out", default=os.path.join(HERE, "..", "results", "bench"))
    ap.add_argument("--logs", default=None, help="keep every node's log under LOGS/<run>/ (default: deleted "
                    "with the run's temporary directory, bags included)")
    a = ap.parse_args(argv)
    which = a.only or ["bridge_10min", "sim_1h", "sim_1000"]
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)     # Ctrl-C: KeyboardInterrupt, graphs stopped
    rows, failures = [], []
    with tempfile.TemporaryDirectory(prefix="piezo-soak-") as tmp:
        for run, seconds, port in (("bridge_10min", a.bridge_s, 47988), ("bridge_long", a.bridge_long_s, 47987)):
            if run in which:
                print("soak: %s: bridge graph, %g s real time at 20 kHz, recorded" % (run, seconds), file=sys.stderr,
                      flush=True)
                over = {"loop_node": {"max_experiment_s": seconds + 10, "bridge_port": port},
                        "target_emulator": {"port": port}}
                soak_long(run, "bridge", over, seconds, tmp, rows, failures, logs=a.logs)
        if "sim_1h" in which:
            print("soak: simulated graph, one %g s experiment, recorded" % a.hour_s, file=sys.stderr, flush=True)
            soak_long("sim_1h", "sim", {"loop_node": {"max_experiment_s": a.hour_s + 10}}, a.hour_s, tmp, rows,
                      failures, peak_bound=PEAK_BOUND_MB, logs=a.logs)
        if "sim_1000" in which:
            print("soak: %d consecutive experiments through the simulated graph" % a.experiments, file=sys.stderr,
                  flush=True)
            soak_many("sim_1000", a.experiments, tmp, rows, failures, logs=a.logs)
    rows.append(row("soak_bounds_exceeded", float(len(failures)), "bounds exceeded or runs failed", 0.0))
    os.makedirs(a.out, exist_ok=True)
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    doc = json.dumps(rows, indent=1) + "\n"
    name = "soak.json" if not a.only else "soak-%s.json" % "-".join(which)
    for n in (name, "soak-%s.json" % stamp):
        with open(os.path.join(a.out, n), "w") as f:
            f.write(doc)
    w = max(len(r_["name"]) for r_ in rows)
    for r_ in rows:
        v = "%12.5g" % r_["value"] if r_["value"] is not None else "%12s" % "-"
        b = "" if r_["baseline_value"] is None else "bound %g" % r_["baseline_value"]
        print("%-*s %s  %-14s %s" % (w, r_["name"], v, b, r_["unit"]))
    for f in failures:
        print("soak: FAILED: %s" % f)
    print("soak: wrote %s" % os.path.join(a.out, name))
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
