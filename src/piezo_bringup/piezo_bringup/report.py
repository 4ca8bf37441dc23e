"""Report of a campaign: loop analysis, tables beside the paper's, figures, summary.json.

Figures (PNG): fig03 hysteresis identification, fig05 H^-1 validation at 1 Hz, fig06
frequency response and Levy fit, fig08 feed-forward-only tracking, fig09-11 Bode plots of
G / N_f G, open and closed loop with and without the notch, fig12-14 tracking errors.
"""
import base64
import dataclasses
import json
import math
import os
import re

import numpy as np

__all__ = ["analyse_design", "write_report", "summary_dict"]


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def analyse_design(model):
    """Loop analysis from the identified model and the design, continuous (as Eqs. 5, 8, 9 state
    it: G alone) and discrete (as implemented: 20 kHz, forward-Euler PI, Tustin notch, ZOH, loop
    delay, and the hysteresis' gain in front of G, ``loop_analysis.hysteresis_gain_um_per_v``)."""
    from piezo_feedback.loop_analysis import analyse_loop, model_design
    designs = {"without_notch": model_design(model, "pi_without_notch"), "with_notch": model_design(model, "pi")}
    if "pi_tuned" in model:
        designs["tuned"] = model_design(model, "pi_tuned")
    if "pi_quiet" in model:
        designs["quiet"] = model_design(model, "pi_quiet")
    out = {"designs": designs, "continuous": {}, "discrete": {},
           "plant_gain_um_per_v": designs["with_notch"].plant_gain}
    for name, d in designs.items():
        for kind, disc in (("continuous", False), ("discrete", True)):
            a = analyse_loop(d if disc else dataclasses.replace(d, plant_gain=1.0), discrete=disc)
            out[kind][name] = {"phase_margin_deg": _finite(a.phase_margin_deg),
                               "gain_margin_db": _finite(a.gain_margin_db), "bandwidth_hz": _finite(a.bandwidth_hz),
                               "peak_sensitivity_db": _finite(a.peak_sensitivity_db), "stable": a.stable}
    return out


def summary_dict(cfg, profile, model, analysis, rows, ff_row, wall_s):
    from piezo_core.stage import load_stage_profile
    st = load_stage_profile(profile)
    bw = st.bouc_wen
    recs = {}
    m = model
    n0 = m["notches"][0] if m["notches"] else {}
    return {
        "plant": {"profile": st.name, "sample_rate_hz": st.sample_rate_hz,
                  "truth": {"bouc_wen": bw.as_dict(), "linear": {"f_n_hz": st.modes[0].f_n_hz, "zeta": st.modes[0].zeta,
                                                                 "modes": [vars(x) for x in st.modes]},
                            "loop_delay_samples": st.delay_samples},
                  "sensor_noise_um": st.noise_std_um},
        "identification": {
            "bouc_wen": {k: m["bouc_wen"][k] for k in ("alpha", "beta", "gamma", "d", "fitness")},
            "linear": {k: m["linear"][k] for k in ("num", "den", "f_n_hz", "zeta")},
            "hysteresis_compensation": recs or None,
        },
        "design": {"notch": {k: n0.get(k) for k in ("zeta_n", "f_n_hz", "zeta_d", "f_d_hz", "k")},
                   "pi": dict(m["pi"]), "pi_without_notch": dict(m["pi_without_notch"]),
                   "pi_tuned": dict(m.get("pi_tuned", {})), "pi_quiet": dict(m.get("pi_quiet", {})),
                   "loop_delay_samples": m["loop_delay_samples"],
                   "preview_samples": m["inverse"]["preview_samples"]},
        "loop_analysis": {"continuous": analysis["continuous"], "discrete": analysis["discrete"],
                          "plant_gain_um_per_v": analysis["plant_gain_um_per_v"]},
        "tracking": [{k: r[k] for k in ("reference", "frequencies_hz", "amplitude_um", "controller", "e_pv_um",
                                        "e_rms_um", "n_samples", "bag")} for r in rows],
        "feedforward_only": {k: ff_row[k] for k in ("reference", "frequencies_hz", "amplitude_um", "e_pv_um",
                                                    "e_rms_um", "n_samples", "bag")},
        "campaign": {"wall_time_s": wall_s, "offset_um": cfg["offset_um"],
                     "sine_amplitude_um": cfg["sine_amplitude_um"],
                     "multisine_amplitude_um": cfg["multisine_amplitude_um"], "measure_s": cfg["measure_s"]},
    }


# ---- figures ---------------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out, name):
    path = os.path.join(out, name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return name


def figures(out, model, analysis, rows, ff_row, records):
    from piezo_core.bouc_wen import BoucWen, BoucWenParams
    from piezo_feedback.loop_analysis import frequency_grid, open_loop_response
    from piezo_feedback.notch import NotchParams, notch_tf
    from .bags import read_telemetry
    plt = _plt()
    figs = {}
    fs = model["sample_rate_hz"]
    # Fig. 3: hysteresis identification
    v, y = records["v"], records["y"]
    ym = BoucWen(BoucWenParams.from_array(records["bouc_wen"]), v0_v=v[0]).process(v)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(v, y, lw=1, label="measured (simulated stage)")
    ax[0].plot(v, ym, "--", lw=1, label="Bouc-Wen model")
    ax[0].set(xlabel="voltage [V]", ylabel="displacement [um]", title="Fig. 3: 1 Hz hysteresis loop")
    ax[0].legend()
    ax[1].semilogy(records["pso_history"])
    ax[1].set(xlabel="PSO iteration", ylabel="best Eq. 2 fitness", title="PSO convergence")
    figs["fig03"] = _save(fig, out, "fig03_hysteresis_identification.png")
    # Fig. 5: H^-1 validation
    t = np.arange(records["y_r"].size) / fs
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(records["y_r"], records["y_without"], lw=1, label="without H^-1")
    ax[0].plot(records["y_r"], records["y_with"], lw=1, label="with H^-1")
    ax[0].set(xlabel="reference [um]", ylabel="position [um]", title="Fig. 5: 1 Hz, with / without compensation")
    ax[0].legend()
    ax[1].plot(t, records["y_without"] - records["y_r"], lw=1, label="without")
    ax[1].plot(t, records["y_with"] - records["y_r"], lw=1, label="with")
    ax[1].set(xlabel="time [s]", ylabel="error [um]")
    ax[1].legend()
    figs["fig05"] = _save(fig, out, "fig05_hysteresis_compensation.png")
    # Fig. 6: frequency response and Levy fit
    f, H = records["frf_f"], records["frf_H"]
    band = (f > 1) & (f < 1000) & (records["frf_coh"] > 0.5)     # only where the excitation had energy
    s = 2j * np.pi * f[band]
    G = np.polyval(records["levy_num"], s) / np.polyval(records["levy_den"], s)
    delay = (records["loop_delay_samples"] + 0.5) / fs
    fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    ax[0].semilogx(f[band], 20 * np.log10(np.abs(H[band])), lw=1, label="measured (H1, Welch)")
    ax[0].semilogx(f[band], 20 * np.log10(np.abs(G)), "--", label="Levy fit (2nd order)")
    ax[0].set(ylabel="magnitude [dB]", title="Fig. 6: compensated stage (points with coherence > 0.5)")
    ax[0].legend()
    ax[1].semilogx(f[band], np.degrees(np.unwrap(np.angle(H[band] * np.exp(1j * 2 * np.pi * f[band] * delay)))),
                   lw=1, label="measured, loop delay removed")
    ax[1].semilogx(f[band], np.degrees(np.unwrap(np.angle(G))), "--", label="Levy fit")
    ax[1].set(xlabel="frequency [Hz]", ylabel="phase [deg]")
    ax[1].legend()
    figs["fig06"] = _save(fig, out, "fig06_frequency_response.png")
    # Fig. 8: feed-forward only
    tel = read_telemetry(os.path.join(out, ff_row["bag"]))
    n = min(2000, tel["position_um"].size)
    t = np.arange(n) / fs
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, tel["reference_um"][-n:], lw=1, label="reference")
    ax.plot(t, tel["position_um"][-n:], lw=1, label="position (feed-forward only)")
    ax.set(xlabel="time [s]", ylabel="um", title="Fig. 8: feed-forward tracking of a 40 Hz sine")
    ax.legend()
    figs["fig08"] = _save(fig, out, "fig08_feedforward.png")
    # Figs. 9-11: Bode plots
    fr = frequency_grid(0.1, 2000, 2000, fs)
    sj = 2j * np.pi * fr
    Gs = np.polyval(model["linear"]["num"], sj) / np.polyval(model["linear"]["den"], sj)
    N = np.ones_like(sj)
    for nn in model["notches"]:
        b, a = notch_tf(NotchParams(**nn))
        N = N * np.polyval(b, sj) / np.polyval(a, sj)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.semilogx(fr, 20 * np.log10(np.abs(Gs)), label="G")
    ax.semilogx(fr, 20 * np.log10(np.abs(N * Gs)), label="N_f G")
    ax.set(xlabel="frequency [Hz]", ylabel="magnitude [dB]", title="Fig. 9: with and without the notch")
    ax.legend()
    figs["fig09"] = _save(fig, out, "fig09_notch.png")
    for fig_no, title, fn in (("fig10", "open loop L", lambda L: L), ("fig11", "closed loop T", lambda L: L / (1 + L))):
        fig, ax = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
        for name, d in analysis["designs"].items():
            for disc, style in ((False, "-"), (True, ":")):
                L = open_loop_response(d if disc else dataclasses.replace(d, plant_gain=1.0), fr, discrete=disc)
                X = fn(L)
                kind = "discrete, delay, k_h %.2f um/V" % d.plant_gain if disc else "continuous, G alone"
                lab = "%s (%s)" % (name, kind)
                ax[0].semilogx(fr, 20 * np.log10(np.abs(X)), style, lw=1, label=lab)
                ax[1].semilogx(fr, np.degrees(np.unwrap(np.angle(X))), style, lw=1)
        ax[0].set(ylabel="magnitude [dB]", title="Fig. %s: %s" % (fig_no[3:], title))
        ax[0].legend(fontsize=7)
        ax[1].set(xlabel="frequency [Hz]", ylabel="phase [deg]")
        figs[fig_no] = _save(fig, out, "%s_%s.png" % (fig_no, "open_loop" if fig_no == "fig10" else "closed_loop"))
    # Figs. 12-14: tracking errors
    groups = {"fig12": ["sine_40hz"], "fig13": ["multisine_10_50hz"], "fig14": ["sine_20hz", "sine_50hz", "sine_70hz"]}
    for fig_no, refs in groups.items():
        fig, axes = plt.subplots(len(refs), 1, figsize=(9, 3 * len(refs)), squeeze=False)
        for ax, ref in zip(axes[:, 0], refs):
            for r in rows:
                if r["name"] != ref or r["controller"] == "pi":
                    continue
                tel = read_telemetry(os.path.join(out, r["bag"]))
                n = min(4000, tel["error_um"].size)
                ax.plot(np.arange(n) / fs, tel["error_um"][-n:], lw=0.8,
                        label="%s (e_rms %.3f um)" % (r["controller"], r["e_rms_um"]))
            ax.set(xlabel="time [s]", ylabel="error x - x_d [um]", title="%s: %s" %
                   (fig_no.replace("fig", "Fig. "), ref))
            ax.legend(fontsize=8)
        figs[fig_no] = _save(fig, out, "%s_tracking_%s.png" % (fig_no, "_".join(refs)))
    return figs


# ---- text ------------------------------------------------------------------------------------
def _table(cfg, rows, table):
    ctrls = cfg["controllers"]
    refs = [r for r in cfg["references"] if r["table"] == table]
    if not refs:
        return "(No reference of Table %d in this campaign's configuration.)" % table
    lines = ["| reference | metric | paper PI (notch) | paper composite | " + " | ".join(ctrls) + " |",
             "|---|---|---|---|" + "---|" * len(ctrls)]
    for ref in refs:
        paper = cfg["paper"].get(ref["name"], {})
        for i, metric in enumerate(("e_pv_um", "e_rms_um")):
            vals = []
            for c in ctrls:
                v = [r[metric] for r in rows if r["name"] == ref["name"] and r["controller"] == c]
                vals.append("%.3f" % v[0] if v else "-")
            pp = paper.get("pi_notch", [None, None])[i]
            pc = paper.get("composite", [None, None])[i]
            lines.append("| %s | %s | %s | %s | %s |" % (ref["name"], metric, pp, pc, " | ".join(vals)))
    return "\n".join(lines)


def write_report(out, cfg, profile, model, analysis, rows, ff_row, wall_s, node_exit_codes=None, beyond=None):
    """report.md, report.html, the figures and summary.json (written here only) into ``out``;
    ``beyond``: the result of :func:`piezo_bringup.beyond.run_beyond` (its section, rows and figures)."""
    from piezo_ident.identify import load_report
    records = load_report(os.path.join(out, "model_records.npz"))
    summary = summary_dict(cfg, profile, model, analysis, rows, ff_row, wall_s)
    if node_exit_codes is not None:
        summary["campaign"]["node_exit_codes"] = node_exit_codes
    summary["identification"]["hysteresis_compensation"] = {
        k[len("comp_"):]: float(v) for k, v in records.items() if k.startswith("comp_")}
    if beyond is not None:
        from .beyond import summary_rows
        summary.update(summary_rows(beyond))
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    figs = figures(out, model, analysis, rows, ff_row, records)
    truth = summary["plant"]["truth"]
    idn = summary["identification"]
    la = analysis
    ratio = {}
    for ref in cfg["references"]:
        comp = [r["e_rms_um"] for r in rows if r["name"] == ref["name"] and r["controller"] == "composite"]
        pin = [r["e_rms_um"] for r in rows if r["name"] == ref["name"] and r["controller"] == "pi_notch"]
        if comp and pin:
            ratio[ref["name"]] = comp[0] / pin[0]
    pi_row = [r for r in rows if r["controller"] == "pi"]
    md = ["# Composite piezo control: campaign report", "",
          "Stage: simulated **%s** (Bouc-Wen alpha %.3g, beta %.3g, gamma %.3g, d %.3g; first mode %.2f Hz, zeta %.4f; "
          "higher mode(s) %s; loop delay %d samples; sensor noise %.3g um rms; 16-bit DAC, 24-bit ADC) at %.0f Hz. "
          "References run around %.1f um: sines of %.1f um amplitude, the multisine with %.1f um per component, "
          "after a smooth lead-in; metrics over the last %.1f s (%d samples) of the measured position, error = x - x_d."
          % (profile, truth["bouc_wen"]["alpha"], truth["bouc_wen"]["beta"], truth["bouc_wen"]["gamma"],
             truth["bouc_wen"]["d"], truth["linear"]["f_n_hz"], truth["linear"]["zeta"],
             ", ".join("%.0f Hz" % m_["f_n_hz"] for m_ in truth["linear"]["modes"][1:]) or "none",
             truth["loop_delay_samples"], summary["plant"]["sensor_noise_um"], summary["plant"]["sample_rate_hz"],
             cfg["offset_um"], cfg["sine_amplitude_um"], cfg["multisine_amplitude_um"], cfg["measure_s"],
             int(cfg["measure_s"] * summary["plant"]["sample_rate_hz"])), "",
          "Everything ran through the ROS 2 graph (loop, monitor, recorder and identification nodes); wall time of "
          "the experiments %.1f s." % wall_s, "",
          "## Identification (Sects. 3.1-3.2)", "",
          "| | alpha [um/V] | beta [1/V] | gamma [1/V] | d [um/V] | Eq. 2 fitness |", "|---|---|---|---|---|---|",
          "| paper | 0.78 | 0.009 | 0.007 | 2.0 | 2 % |",
          "| stage truth | %.4g | %.4g | %.4g | %.4g | |" % tuple(
              truth["bouc_wen"][k] for k in ("alpha", "beta", "gamma", "d")),
          "| identified | %.4g | %.4g | %.4g | %.4g | %.3f %% "
          "|" % (tuple(idn["bouc_wen"][k] for k in ("alpha", "beta", "gamma", "d"))
                 + (100 * idn["bouc_wen"]["fitness"],)), "",
          "Linear model (Levy + Sanathanan-Koerner on the delay-corrected H1 response): G(s) = %.4g / (s^2 + "
          "%.4g s + %.4g), "
          "f_n %.2f Hz (truth %.2f), zeta %.4f (truth %.4f); paper Eq. 5: 3.62e5 / (s^2 + 35.6 s + 3.62e5)."
          % (idn["linear"]["num"][-1], idn["linear"]["den"][1], idn["linear"]["den"][2], idn["linear"]["f_n_hz"],
             truth["linear"]["f_n_hz"], idn["linear"]["zeta"], truth["linear"]["zeta"]), "",
          "H^-1 at 1 Hz (Fig. 5): e_pv %.3f um without, %.3f um with compensation."
          % (idn["hysteresis_compensation"]["e_pv_um_without"], idn["hysteresis_compensation"]["e_pv_um_with"]), "",
          "![](%s) ![](%s) ![](%s)" % (figs["fig03"], figs["fig05"], figs["fig06"]), "",
          "## Loop analysis (Figs. 9-11)", "",
          "| loop | PM cont. [deg] | GM cont. [dB] | BW cont. [Hz] | PM discrete [deg] | GM discrete [dB] | BW "
          "discrete [Hz] | stable (discrete) |",
          "|---|---|---|---|---|---|---|---|"]
    for name in la["designs"]:
        cc, dd = la["continuous"][name], la["discrete"][name]
        fmt = lambda x: "inf" if x is None else "%.2f" % x  # noqa: E731
        md.append("| %s | %s | %s | %s | %s | %s | %s | %s |" % (name, fmt(cc["phase_margin_deg"]),
                                                                 fmt(cc["gain_margin_db"]),
                                                                 fmt(cc["bandwidth_hz"]), fmt(dd["phase_margin_deg"]),
                                                                 fmt(dd["gain_margin_db"]), fmt(dd["bandwidth_hz"]),
                                                                 dd["stable"]))
    md += ["", "Paper: 4 deg / 2.3 Hz without the notch (reproduced in continuous time), 39 deg / 72 Hz with it. "
           "With Eqs. 5, 8, 9 as stated and k = (f_d/f_n)^2 the continuous loop gives about 63 deg and 41 Hz instead: "
           "no single notch gain gives both of the paper's numbers, and a loop delay lowers the margin but also the "
           "bandwidth; the paper's figure was most likely measured on the hardware. The discrete loop as implemented "
           "has %d samples of delay and, in front of G, the hysteresis' gain (%.3f um/V: the PI's output is a "
           "voltage, and G, identified from the displacement H^-1 was asked for, takes um), which the paper's analysis "
           "(the continuous columns, G alone) leaves out; both cost margin; **without the notch the paper's PI "
           "(kp 0.73, ki 20) has a 4 deg margin in continuous time, which the discrete loop turns negative: it is "
           "unstable on this stage**, and its tracking rows show it."
           % (model["loop_delay_samples"], la["plant_gain_um_per_v"]), "",
           "![](%s) ![](%s) ![](%s)" % (figs["fig09"], figs["fig10"], figs["fig11"]), "",
           "## Feed-forward only (Fig. 8)", "",
           "40 Hz sine, H^-1 G^-1 feed-forward alone: e_pv %.3f um, e_rms %.3f um." % (
               ff_row["e_pv_um"], ff_row["e_rms_um"]),
           "", "![](%s)" % figs["fig08"], "",
           "## Tracking (Tables 1-2, Figs. 12-14), e_pv / e_rms in um", "", "### Table 1", "", _table(cfg, rows, 1), "",
           "### Table 2", "", _table(cfg, rows, 2), "",
           "composite / pi_notch e_rms: " + ", ".join("%s %.2f" % kv for kv in ratio.items())
           + " (the paper's ratios are 0.44-0.59).", "",
           "![](%s) ![](%s) ![](%s)" % (figs["fig12"], figs["fig13"], figs["fig14"]), "",
           "## Where the numbers differ from the paper, and why", "",
           "- The stage is simulated: its Bouc-Wen and first mode are the paper's identified values, the rest "
           "(higher mode, "
           "delay, creep, noise, converters) are this project's documented choices. The paper's absolute errors "
           "depend on "
           "amplitudes and a noise level it does not state; here the sensor noise alone gives e_pv of about 8 x "
           "%.3f um."
           % summary["plant"]["sensor_noise_um"],
           "- The composite controller beats the high-gain PI by more than the paper's factor 2: its "
           "feed-forward inverts "
           "an identified model of a stage that really is Bouc-Wen + second order, with the loop delay "
           "compensated by a "
           "%.1f-sample preview of the known reference; on real hardware model error is "
           "larger." % model["inverse"]["preview_samples"],
           "- `pi` (paper gains without the notch) is unstable in the discrete loop with delay (see above)%s."
           % ("" if not pi_row else "; its errors are those of a loop in a limit cycle at the voltage limits, which "
              "drives the reading to the ADC rail. The loop's sensor guard would trip on that (at about sample 14,800: "
              "measurement out of the sensor range, output ramped to 0 V), and its following-error check "
              "earlier (0.15 s into the 40 Hz sine); the campaign widens the guard's range to the whole ADC range "
              "and turns the following-error check off for this part (campaign.yaml, loop_node) so that the row "
              "can be recorded"),
           "- Loop-analysis numbers with the notch differ from the paper's 39 deg / 72 Hz as explained above.", ""]
    if beyond is not None:
        from .beyond import beyond_figures, beyond_markdown
        bf = beyond_figures(beyond, out, lambda fig, name: _save(fig, out, name))
        md += beyond_markdown(beyond) + ["![](%s)" % bf[k] for k in sorted(bf)] + [""]
    with open(os.path.join(out, "report.md"), "w") as f:
        f.write("\n".join(md))
    write_html(out, "\n".join(md))
    return summary


_STYLE = ("body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:collapse;margin:1em 0}"
          "td,th{border:1px solid #999;padding:2px 6px}img{max-width:100%}")


def write_html(out, markdown_text, name="report.html"):
    """``out/name``: the report rendered by Python-Markdown (tables extension), self-contained (each
    figure embedded as a data URI).  Returns the path."""
    import markdown
    body = markdown.markdown(_tables_as_blocks(markdown_text), extensions=["tables"], output_format="html")

    def embed(m):
        with open(os.path.join(out, m.group(1)), "rb") as f:
            return 'src="data:image/png;base64,%s"' % base64.b64encode(f.read()).decode()
    body = re.sub(r'src="([^":]+\.png)"', embed, body)
    path = os.path.join(out, name)
    with open(path, "w") as f:
        f.write("<!doctype html>\n<html><head><meta charset='utf-8'><title>piezo campaign report</title>"
                "<style>%s</style></head><body>\n%s\n</body></html>\n" % (_STYLE, body))
    return path


def _tables_as_blocks(text):
    """Markdown needs a table to be a block of its own: a blank line before and after it."""
    out = []
    for line in text.split("\n"):
        if out and out[-1].strip() and line.startswith("|") != out[-1].startswith("|"):
            out.append("")
        out.append(line)
    return "\n".join(out)
