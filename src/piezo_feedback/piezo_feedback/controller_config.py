"""Notch sections and PI parameters of a named controller (table in piezo_core.controller_table)."""
from dataclasses import dataclass

from piezo_core.controller_table import CONTROLLERS, controller_kind
from piezo_core.model_file import validate_model
from piezo_core.validation import PiezoValueError

from .notch import NotchParams
from .pi import PIParams

__all__ = ["ControllerConfig", "controller_config", "CONTROLLERS"]


@dataclass(frozen=True)
class ControllerConfig:
    name: str
    notches: tuple          # NotchParams sections in the error path
    pi: PIParams
    feedback: bool
    feedforward: bool
    open_loop_voltage: bool


def controller_config(model, name):
    """:class:`ControllerConfig` of controller ``name`` for ``model``.

    Raises
    ------
    PiezoValueError
        For an unknown name, or ``composite_tuned`` on a model without ``pi_tuned``.
    """
    m = validate_model(model)
    kind = controller_kind(name)
    if kind.gains not in m:
        raise PiezoValueError("controller %r needs '%s' in the model" % (name, kind.gains))
    lim = m["limits"]
    aw = m["anti_windup"]
    pi = PIParams(kp=m[kind.gains]["kp"], ki=m[kind.gains]["ki"], sample_rate_hz=m["sample_rate_hz"],
                  u_min_v=lim["u_min_v"], u_max_v=lim["u_max_v"], slew_rate_v_per_s=lim["slew_rate_v_per_s"],
                  anti_windup=aw["mode"], kb=aw["kb"] if aw["kb"] > 0 else None)
    notches = tuple(NotchParams(**n) for n in m["notches"]) if kind.notch else ()
    return ControllerConfig(name=name, notches=notches, pi=pi, feedback=kind.feedback, feedforward=kind.feedforward,
                            open_loop_voltage=kind.open_loop_voltage)
