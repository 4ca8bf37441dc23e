"""Identify the simulated stage through the loop and save the model.

    tools/with-env.sh python examples/identify_and_save_model.py my_stage.yaml

The identification node runs the paper's excitations as open-loop experiments of the loop node
(a 1 Hz voltage sine for Bouc-Wen by PSO, band-limited noise through H^-1 for the Levy fit) and
publishes the model, which the graph applies from its next experiment on.  Here it is also
saved where asked and read back, and it says how far the first mode may move (a sample mounted
on the stage lowers it) before each loop goes unstable: past that, identify again.
"""
import sys

from piezo_bringup.session import Session
from piezo_feedback.loop_analysis import describe_tolerance


def main(path="identified_model.yaml"):
    with Session("sim") as s:
        model = s.identify()
        s.save_model(model, path)
    again = Session.load_model(path)
    assert again == model, "the saved model does not read back equal"
    bw, lin = model["bouc_wen"], model["linear"]
    print("model v%d saved to %s" % (model["model_version"], path))
    print("Bouc-Wen alpha=%.4f beta=%.5f gamma=%.5f d=%.4f (Eq. 2 fitness %.3f %%)"
          % (bw["alpha"], bw["beta"], bw["gamma"], bw["d"], 100 * bw["fitness"]))
    print("G(s) = %.4g / (s^2 + %.4g s + %.4g): f_n %.2f Hz, zeta %.4f"
          % (lin["num"][-1], lin["den"][1], lin["den"][2], lin["f_n_hz"], lin["zeta"]))
    print("PI with notch kp=%.3f ki=%.1f; auto-tuned kp=%.3f ki=%.1f"
          % (model["pi"]["kp"], model["pi"]["ki"], model["pi_tuned"]["kp"], model["pi_tuned"]["ki"]))
    tol = model["identification"]["mode_shift_tolerance"]
    for ctrl, key in (("composite", "pi"), ("composite_tuned", "pi_tuned")):
        t = tol[key]
        extra = ("; a payload of up to %.1f %% of the moving mass" % (100 * (t["mass_ratio_max"] - 1))
                 if t.get("mass_ratio_max") else "")
        print("%s stays stable for first-mode shifts of %s%s" % (ctrl, describe_tolerance(t), extra))


if __name__ == "__main__":
    main(*sys.argv[1:2])
