"""The paper's 40 Hz comparison (Table 1): the high-gain PI with notch against the composite controller.

    tools/with-env.sh python examples/paper_40hz_comparison.py

Starts the simulated graph, identifies the stage through the loop exactly as ``make run`` does,
then runs the campaign's 40 Hz reference (2 um around 6 um, 0.2 s ramp, 0.1 s fade-in, the last
1 s measured) with both controllers and prints their metrics.
"""
from piezo_bringup.session import Session
from piezo_core.signals import Sine

# the campaign's sine_40hz (config/campaign.yaml): ramp 0.2 s + fade 0.1 s + settle 0.5 s + 1 s measured
REFERENCE = Sine(40.0, 2.0, 6.0, duration_s=1.8, ramp_s=0.2, fade_s=0.1)
SETTLE_S = 0.8


def main():
    with Session("sim") as s:
        s.identify()                       # the paper's identification: Bouc-Wen by PSO, G by Levy, notch, PI
        for controller in ("pi_notch", "composite"):
            r = s.run(REFERENCE, controller, settle_s=SETTLE_S)
            print("%-10s e_pv_um=%r e_rms_um=%r" % (controller, r.metrics.e_pv_um, r.metrics.e_rms_um))


if __name__ == "__main__":
    main()
