"""The controllers of the paper's experiments, built from one model dict.

=================  =======  ===========================  ==================
name               notch    PI gains                     feed-forward
=================  =======  ===========================  ==================
``pi``             no       ``pi_without_notch`` (0.73, 20)  no
``pi_notch``       yes      ``pi`` (0.73, 280)           no
``composite``      yes      ``pi``                       H^-1 . G^-1
``composite_tuned`` yes     ``pi_tuned`` (auto-tuned)    H^-1 . G^-1
``feedforward``    --       feedback off                 H^-1 . G^-1
``open_loop``      --       feedback off                 the voltage itself
=================  =======  ===========================  ==================
"""
from dataclasses import dataclass

from piezo_core.model_file import validate_model
from piezo_core.validation import PiezoValueError

from .notch import NotchParams
from .pi import PIParams

__all__ = ["ControllerConfig", "controller_config", "CONTROLLERS"]

CONTROLLERS = ("pi", "pi_notch", "composite", "composite_tuned", "feedforward", "open_loop")


@dataclass(frozen=True)
class ControllerConfig:
    name: str
    notches: tuple          # NotchParams sections in the error path
    pi: PIParams
    feedback: bool          # False: the loop runs open (servo off)
    feedforward: bool       # True: u_ff = H^-1 G^-1 (y_r)
    open_loop_voltage: bool  # True: the "reference" is a voltage sent as u_ff


def controller_config(model, name):
    """:class:`ControllerConfig` of controller ``name`` for ``model``.

    Raises
    ------
    PiezoValueError
        For an unknown name, or ``composite_tuned`` on a model without ``pi_tuned``.
    """
    m = validate_model(model)
    if name not in CONTROLLERS:
        raise PiezoValueError("unknown controller %r (known: %s)" % (name, ", ".join(CONTROLLERS)))
    gains = {"pi": "pi_without_notch", "pi_notch": "pi", "composite": "pi", "composite_tuned": "pi_tuned",
             "feedforward": "pi", "open_loop": "pi"}[name]
    if gains not in m:
        raise PiezoValueError("controller %r needs '%s' in the model" % (name, gains))
    lim = m["limits"]
    aw = m["anti_windup"]
    pi = PIParams(kp=m[gains]["kp"], ki=m[gains]["ki"], sample_rate_hz=m["sample_rate_hz"],
                  u_min_v=lim["u_min_v"], u_max_v=lim["u_max_v"], slew_rate_v_per_s=lim["slew_rate_v_per_s"],
                  anti_windup=aw["mode"], kb=aw["kb"] if aw["kb"] > 0 else None)
    use_notch = name not in ("pi",)
    notches = tuple(NotchParams(**n) for n in m["notches"]) if use_notch else ()
    return ControllerConfig(name=name, notches=notches, pi=pi,
                            feedback=name in ("pi", "pi_notch", "composite", "composite_tuned"),
                            feedforward=name in ("composite", "composite_tuned", "feedforward"),
                            open_loop_voltage=name == "open_loop")
