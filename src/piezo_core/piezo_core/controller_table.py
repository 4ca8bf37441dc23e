"""The controllers of the paper's experiments: which parts of Fig. 2 each one uses.

=================== ======= ============================== ==================
name                notch   PI gains (model key)           feed-forward
=================== ======= ============================== ==================
``pi``              no      ``pi_without_notch`` (0.73, 20) no
``pi_notch``        yes     ``pi`` (0.73, 280)             no
``composite``       yes     ``pi``                         H^-1 . G^-1
``composite_tuned`` yes     ``pi_tuned`` (auto-tuned)      H^-1 . G^-1
``composite_quiet`` yes     ``pi_quiet`` (a few Hz)        H^-1 . G^-1
``feedforward``     --      feedback off                   H^-1 . G^-1
``open_loop``       --      feedback off                   the voltage itself
=================== ======= ============================== ==================

``composite_quiet`` is for references learned trial to trial (ILC): the learned feed-forward makes
the motion, the loop (``pi`` scaled to cross over at a few Hz, ``piezo_ident.design.quiet_pi``) only
holds slow drift, and puts next to none of the sensor noise into the stage.
"""
from dataclasses import dataclass

from .validation import PiezoValueError

__all__ = ["ControllerKind", "CONTROLLERS", "controller_kind"]


@dataclass(frozen=True)
class ControllerKind:
    name: str
    notch: bool
    gains: str              # model key of the PI gains
    feedback: bool          # False: the loop runs open (servo off)
    feedforward: bool       # True: u_ff = H^-1 G^-1 (y_r)
    open_loop_voltage: bool  # True: the "reference" is a voltage sent as u_ff


CONTROLLERS = {k.name: k for k in (
    ControllerKind("pi", False, "pi_without_notch", True, False, False),
    ControllerKind("pi_notch", True, "pi", True, False, False),
    ControllerKind("composite", True, "pi", True, True, False),
    ControllerKind("composite_tuned", True, "pi_tuned", True, True, False),
    ControllerKind("composite_quiet", True, "pi_quiet", True, True, False),
    ControllerKind("feedforward", True, "pi", False, True, False),
    ControllerKind("open_loop", False, "pi", False, False, True),
)}


def controller_kind(name):
    """The :class:`ControllerKind` called ``name``; raises for an unknown one."""
    if name not in CONTROLLERS:
        raise PiezoValueError("unknown controller %r (known: %s)" % (name, ", ".join(CONTROLLERS)))
    return CONTROLLERS[name]
