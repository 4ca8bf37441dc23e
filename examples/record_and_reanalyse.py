"""Record an experiment into a bag, then re-analyse the bag alone.

    tools/with-env.sh python examples/record_and_reanalyse.py bags/composite_40hz

The graph's recorder writes the experiment (every telemetry block, the decimated per-sample
topic, the announcement) into one MCAP bag with the message definitions stored; the metrics are
then computed again from the bag, without the graph, and compared with the live ones.
"""
import sys

from piezo_bringup.replay import analyse
from piezo_bringup.session import Session
from piezo_core.signals import Sine


def main(bag="bags/composite_40hz"):
    with Session("sim") as s:
        live = s.run(Sine(40.0, 2.0, 6.0, duration_s=1.5, ramp_s=0.2, fade_s=0.1), "composite", settle_s=0.5, bag=bag)
    again = analyse(live.bag_path, plot=live.bag_path + "_error.png")
    print("live:   e_pv_um=%r e_rms_um=%r (%d samples)"
          % (live.metrics.e_pv_um, live.metrics.e_rms_um, live.position_um.size))
    print("replay: e_pv_um=%r e_rms_um=%r (%d samples) from %s" % (again["e_pv_um"], again["e_rms_um"],
                                                                   again["samples"], live.bag_path))
    assert again["e_rms_um"] == live.metrics.e_rms_um and again["e_pv_um"] == live.metrics.e_pv_um
    print("plot: %s_error.png" % live.bag_path)


if __name__ == "__main__":
    main(*sys.argv[1:2])
