"""Simulated piezo stage: the embedded default plant.

Signal path of one sample (the order a real stage imposes)::

    u (V, controller) -> DAC (16 bit, range, quantisation) -> loop delay (n samples)
      -> HV amplifier (voltage range, slew limit) -> V
      -> hysteresis: Bouc-Wen (Eq. 1/3), w = d V - h, or an asymmetric Prandtl-Ishlinskii operator
         (a weighted sum of play operators plus a quadratic term); optionally rate dependent
         (loop width grows with the filtered |dV/dt|)
      -> creep (slow first-order drift, gain kappa, time constant tau): w + c
      -> linear dynamics: first mode of Eq. 5 times unmodelled higher modes (ZOH-exact); a payload
         lowers the first mode (mass ratio)
      -> x (true position, um)
      -> strain gauge: x + white Gaussian noise (seeded, counter based) -> ADC (24 bit) -> y (um)

The controller never sees the truth: it gets ``y``.  All state lives in one float64 array
(see the ``S_*`` offsets) and every parameter in another (``P_*``), so the compiled loop
kernel of ``piezo_feedback.kernel`` and the plant target emulator run exactly this code.

The noise is a pure function of (seed, sample index): a splitmix64 hash turned into a
normal deviate by Box-Muller.  Chunked runs, state save/restore and a second run with the
same seed therefore give identical samples.
"""
import hashlib
import math
import os
from collections import namedtuple
from dataclasses import dataclass, field, asdict

import numpy as np
import scipy.linalg

from .bouc_wen import BoucWenParams, bouc_wen_h_next
from .jit import hot, kernel, scalar
from .validation import (PiezoValueError, read_yaml, require_finite, require_finite_array, require_in_range,
                         require_int_in_range, require_nonnegative, require_positive)
from .block import StatefulBlock, StateField

__all__ = [
    "ModeParams", "StageParams", "SimulatedStage", "load_stage_profile", "stage_profile_path",
    "StageArrays", "stage_step", "stage_measure", "fill_noise", "gauss_pair", "stage_position", "stage_run",
    "quantize", "amplifier", "gauss_noise", "stage_state_load", "stage_state_store", "block_noise",
    "MAX_DELAY_SAMPLES", "PROFILE_DIR", "SENSOR_FAULT_KINDS", "HYSTERESIS_KINDS", "stage_hysteresis",
    "PlayHysteresis", "RateDependence", "Payload", "stage_profile_names", "write_derived_profile",
    "noise_stream",
]

PROFILE_DIR = os.path.join(os.path.dirname(__file__), "profiles")
MAX_DELAY_SAMPLES = 32

# ---- parameter vector layout ----------------------------------------------------------
P_ALPHA, P_BETA, P_GAMMA, P_D = 0, 1, 2, 3
P_DT = 4
P_DAC_MIN, P_DAC_MAX, P_DAC_LSB = 5, 6, 7
P_AMP_MIN, P_AMP_MAX, P_AMP_SLEW = 8, 9, 10
P_DELAY = 11
P_CREEP_GAIN, P_CREEP_A = 12, 13
P_NOISE_STD, P_SEED = 14, 15
P_ADC_MIN, P_ADC_MAX, P_ADC_LSB = 16, 17, 18
P_NX = 19
P_FAULT_KIND, P_FAULT_AT, P_FAULT_VALUE, P_FAULT_HELD = 20, 21, 22, 23   # injected sensor fault
P_HYST_KIND, P_RATE_GAIN, P_RATE_A, P_PLAY_N, P_PLAY_DOWN, P_PLAY_QUAD = 24, 25, 26, 27, 28, 29
P_LEN = 30          # then the play operators' thresholds (P_PLAY_N of them) and their weights
HYSTERESIS_KINDS = {"bouc_wen": 0, "prandtl_ishlinskii": 1}
MAX_PLAYS = 64
# sensor faults a simulated stage can be given (``sensor_fault`` of a profile), kind -> code
SENSOR_FAULT_KINDS = {"nan": 1, "stuck": 2, "offrange": 3, "dropout": 4}
# ---- state vector layout --------------------------------------------------------------
S_K, S_H, S_VP, S_CREEP, S_HEAD = 0, 1, 2, 3, 4
S_DELAY0 = 5
S_X0 = S_DELAY0 + MAX_DELAY_SAMPLES
# after the linear state (nx values): the hysteresis state ``hs``, the filtered |dV/dt| (V/s) of a
# rate-dependent stage, then the play operators' outputs (V) of a Prandtl-Ishlinskii stage

# What the compiled loops take of a stage, as one argument: parameters ``p``, discrete linear
# dynamics ``A``, ``B``, ``C``, state ``s`` (updated in place) and scratch ``xt`` of the linear
# state's length.
StageArrays = namedtuple("StageArrays", ["p", "A", "B", "C", "s", "xt"])


@dataclass(frozen=True)
class ModeParams:
    """One vibration mode ``gain w^2 / (s^2 + 2 zeta w s + w^2)``, w = 2 pi f_n_hz."""

    f_n_hz: float
    zeta: float
    gain: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "f_n_hz", require_positive("mode f_n [Hz]", self.f_n_hz))
        object.__setattr__(self, "zeta", require_in_range("mode zeta", self.zeta, 1e-6, 10.0))
        object.__setattr__(self, "gain", require_finite("mode gain", self.gain))


@dataclass(frozen=True)
class PlayHysteresis:
    """An asymmetric Prandtl-Ishlinskii operator: ``w = sum_i weight_i z_i(V) + quadratic V^2``.

    Play operator i follows the voltage with a backlash: ``z_i = max(V - r_i, min(V + down_ratio r_i,
    z_i))``, threshold ``r_i`` (V) going up and ``down_ratio r_i`` going down (asymmetric loops
    for ``down_ratio`` != 1); the quadratic term bends the loop (steeper at the top).  Not of
    Bouc-Wen form: an identified Bouc-Wen model can only approximate it.
    """

    thresholds_v: tuple
    weights_um_per_v: tuple
    down_ratio: float = 1.0
    quadratic_um_per_v2: float = 0.0

    def __post_init__(self):
        f = object.__setattr__
        r = tuple(require_nonnegative("play threshold [V]", x) for x in self.thresholds_v)
        w = tuple(require_finite("play weight [um/V]", x) for x in self.weights_um_per_v)
        if not 1 <= len(r) <= MAX_PLAYS or len(r) != len(w):
            raise PiezoValueError("prandtl_ishlinskii needs 1..%d thresholds and as many weights, got %d and %d"
                                  % (MAX_PLAYS, len(r), len(w)))
        if list(r) != sorted(r):
            raise PiezoValueError("play thresholds must be ascending, got %r" % (r,))
        f(self, "thresholds_v", r)
        f(self, "weights_um_per_v", w)
        f(self, "down_ratio", require_in_range("play down_ratio", self.down_ratio, 0.1, 10.0))
        f(self, "quadratic_um_per_v2", require_in_range("play quadratic_um_per_v2", self.quadratic_um_per_v2,
                                                        -1.0, 1.0))

    def output(self, v, z):
        """w for voltage ``v`` and play outputs ``z`` (reference formula, not the compiled one)."""
        return float(np.dot(self.weights_um_per_v, z)) + self.quadratic_um_per_v2 * v * v


@dataclass(frozen=True)
class RateDependence:
    """Hysteresis that widens with speed: the play thresholds, or Bouc-Wen's alpha (with d raised by
    as much, so the mean slope d - alpha stays), are scaled by ``rho = 1 + gain_s_per_v |dV/dt|_f``,
    where ``|dV/dt|_f`` is |dV/dt| through a first-order low-pass of time constant ``tau_s`` (long
    against a scan period, so rho follows the scan speed, not the phase within a line)."""

    gain_s_per_v: float
    tau_s: float = 0.02

    def __post_init__(self):
        object.__setattr__(self, "gain_s_per_v", require_in_range("rate gain_s_per_v [s/V]", self.gain_s_per_v,
                                                                  0.0, 1.0))
        object.__setattr__(self, "tau_s", require_positive("rate tau_s [s]", self.tau_s))


@dataclass(frozen=True)
class Payload:
    """A payload on the moving platform: the first mode's frequency becomes ``f_n sqrt(m / (m + payload))``
    and its damping ratio ``zeta sqrt(m / (m + payload))`` (same stiffness and damping coefficient)."""

    moving_mass_kg: float
    payload_kg: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "moving_mass_kg", require_positive("payload moving_mass_kg [kg]",
                                                                    self.moving_mass_kg))
        object.__setattr__(self, "payload_kg", require_in_range("payload payload_kg [kg]", self.payload_kg,
                                                                0.0, 1000.0))

    @property
    def factor(self):
        return math.sqrt(self.moving_mass_kg / (self.moving_mass_kg + self.payload_kg))


def _as(cls, value, what):
    if value is None or isinstance(value, cls):
        return value
    if not isinstance(value, dict):
        raise PiezoValueError("stage %s must be a mapping, got %r" % (what, value))
    try:
        return cls(**value)
    except TypeError as e:
        raise PiezoValueError("stage %s: %s" % (what, e)) from None


@dataclass(frozen=True)
class StageParams:
    """Everything that defines a simulated stage.  Defaults: the "paper stage".

    Units: V for voltages, um for positions, Hz, s.  The stage voltage is the amplifier
    input (DAC) voltage; the amplifier gain is absorbed in the Bouc-Wen alpha and d.
    """

    name: str = "paper_stage"
    sample_rate_hz: float = 20000.0
    bouc_wen: BoucWenParams = field(default_factory=lambda: BoucWenParams(0.78, 0.009, 0.007, 2.0))
    modes: tuple = (ModeParams(95.758, 0.029585, 1.0), ModeParams(1450.0, 0.04, 1.0))
    delay_samples: int = 2
    creep_gain: float = 0.01
    creep_tau_s: float = 1.5
    noise_std_um: float = 0.01
    seed: int = 1
    dac_bits: int = 16
    dac_range_v: tuple = (0.0, 10.0)
    amp_range_v: tuple = (0.0, 10.0)
    amp_slew_v_per_s: float = 5000.0
    adc_bits: int = 24
    adc_range_um: tuple = (-25.0, 25.0)
    sensor_fault: dict = None
    hysteresis: PlayHysteresis = None       # None: the Bouc-Wen of ``bouc_wen``
    rate_dependence: RateDependence = None  # None: rate-independent hysteresis
    payload: Payload = None                 # None: the modes as given
    description: str = ""

    # ``hysteresis`` (kind prandtl_ishlinskii) replaces the Bouc-Wen operator; ``bouc_wen.d`` then
    # only sets the initial state's scale and is otherwise unused.

    # ``sensor_fault`` injects a sensor failure from time ``at_s`` on, to exercise the safety chain:
    #   nan       the reading is NaN (a converter error the driver reports as NaN)
    #   stuck     the reading freezes at its value at ``at_s``
    #   offrange  the signal jumps to ``value_um`` (default 1000); the ADC rails at its range end
    #   dropout   the sensor signal is lost: the reading sits at ``value_um`` (default 0) without noise

    def __post_init__(self):
        f = object.__setattr__
        f(self, "sample_rate_hz", require_in_range("stage sample_rate_hz [Hz]", self.sample_rate_hz, 100.0, 1e7))
        if isinstance(self.bouc_wen, dict):
            f(self, "bouc_wen", BoucWenParams(**self.bouc_wen))
        modes = tuple(m if isinstance(m, ModeParams) else ModeParams(**m) for m in self.modes)
        if not modes:
            raise PiezoValueError("stage needs at least one vibration mode")
        f(self, "modes", modes)
        f(self, "delay_samples", require_int_in_range("stage delay_samples", self.delay_samples, 0,
                                                      MAX_DELAY_SAMPLES))
        f(self, "creep_gain", require_in_range("stage creep_gain", self.creep_gain, 0.0, 1.0))
        f(self, "creep_tau_s", require_positive("stage creep_tau_s [s]", self.creep_tau_s))
        f(self, "noise_std_um", require_nonnegative("stage noise_std_um [um]", self.noise_std_um))
        f(self, "seed", require_int_in_range("stage seed", self.seed, 0, 2**53 - 1))
        f(self, "dac_bits", require_int_in_range("stage dac_bits", self.dac_bits, 0, 32))
        f(self, "adc_bits", require_int_in_range("stage adc_bits", self.adc_bits, 0, 32))
        for nm in ("dac_range_v", "amp_range_v", "adc_range_um"):
            lo, hi = (require_finite("stage %s" % nm, x) for x in getattr(self, nm))
            if not lo < hi:
                raise PiezoValueError("stage %s must be (low, high) with low < high, got %r"
                                      % (nm, getattr(self, nm)))
            f(self, nm, (lo, hi))
        f(self, "amp_slew_v_per_s", require_positive("stage amp_slew_v_per_s [V/s]", self.amp_slew_v_per_s))
        if isinstance(self.hysteresis, dict):
            hy = dict(self.hysteresis)
            kind = hy.pop("kind", None)
            if kind != "prandtl_ishlinskii":
                raise PiezoValueError("stage hysteresis kind must be prandtl_ishlinskii (omit the key for "
                                      "Bouc-Wen), got %r" % (kind,))
            f(self, "hysteresis", _as(PlayHysteresis, hy, "hysteresis"))
        elif self.hysteresis is not None and not isinstance(self.hysteresis, PlayHysteresis):
            raise PiezoValueError("stage hysteresis must be a mapping or PlayHysteresis")
        f(self, "rate_dependence", _as(RateDependence, self.rate_dependence, "rate_dependence"))
        f(self, "payload", _as(Payload, self.payload, "payload"))
        if not isinstance(self.description, str):
            raise PiezoValueError("stage description must be text")
        if self.sensor_fault is not None:
            sf = self.sensor_fault
            if not isinstance(sf, dict) or set(sf) - {"kind", "at_s", "value_um"} or "kind" not in sf:
                raise PiezoValueError("stage sensor_fault must be a mapping {kind, at_s, value_um}, got %r" % (sf,))
            if sf["kind"] not in SENSOR_FAULT_KINDS:
                raise PiezoValueError("stage sensor_fault kind must be one of %s, got %r"
                                      % (", ".join(SENSOR_FAULT_KINDS), sf["kind"]))
            default_value = {"offrange": 1000.0, "dropout": 0.0}.get(sf["kind"], 0.0)
            f(self, "sensor_fault", {"kind": sf["kind"],
                                     "at_s": require_nonnegative("stage sensor_fault at_s [s]", sf.get("at_s", 0.0)),
                                     "value_um": require_finite("stage sensor_fault value_um",
                                                                sf.get("value_um", default_value))})

    @property
    def dt_s(self):
        return 1.0 / self.sample_rate_hz

    @property
    def hysteresis_kind(self):
        return "bouc_wen" if self.hysteresis is None else "prandtl_ishlinskii"

    @property
    def effective_modes(self):
        """The modes the stage has with its payload (the first one lowered), else ``modes``."""
        if self.payload is None or self.payload.payload_kg == 0.0:
            return self.modes
        g = self.payload.factor
        m0 = self.modes[0]
        return (ModeParams(m0.f_n_hz * g, m0.zeta * g, m0.gain),) + tuple(self.modes[1:])

    def to_dict(self):
        d = asdict(self)
        d["modes"] = [asdict(m) for m in self.modes]
        for nm in ("sensor_fault", "hysteresis", "rate_dependence", "payload"):
            if d[nm] is None:
                del d[nm]
        if "hysteresis" in d:
            d["hysteresis"] = dict(kind="prandtl_ishlinskii", **d["hysteresis"])
            for nm in ("thresholds_v", "weights_um_per_v"):
                d["hysteresis"][nm] = list(d["hysteresis"][nm])
        if not d["description"]:
            del d["description"]
        for nm in ("dac_range_v", "amp_range_v", "adc_range_um"):
            d[nm] = list(d[nm])
        return d

    @classmethod
    def from_dict(cls, d):
        d = dict(d)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise PiezoValueError("unknown stage profile keys: %s" % ", ".join(sorted(unknown)))
        if "modes" in d:
            d["modes"] = tuple(d["modes"])
        for nm in ("dac_range_v", "amp_range_v", "adc_range_um"):
            if nm in d:
                d[nm] = tuple(d[nm])
        return cls(**d)

    def with_changes(self, **changes):
        d = self.to_dict()
        d.update(changes)
        return StageParams.from_dict(d)

    # ---- derived quantities -----------------------------------------------------------
    def continuous_state_space(self):
        """(A, B, C) of the series connection of the (effective) modes, states (q_i, q_i' / w_i)."""
        modes = self.effective_modes
        n = 2 * len(modes)
        A = np.zeros((n, n))
        B = np.zeros(n)
        C = np.zeros(n)
        for i, m in enumerate(modes):
            w = 2.0 * math.pi * m.f_n_hz
            j = 2 * i
            A[j, j + 1] = w
            A[j + 1, j] = -w
            A[j + 1, j + 1] = -2.0 * m.zeta * w
            if i == 0:
                B[j + 1] = w * m.gain
            else:
                A[j + 1, j - 2] = w * m.gain  # input of mode i is the position of mode i-1
        C[n - 2] = 1.0
        return A, B, C

    def discrete_state_space(self):
        """ZOH-exact (Ad, Bd, C) at the sample rate."""
        A, B, C = self.continuous_state_space()
        n = A.shape[0]
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A * self.dt_s
        M[:n, n] = B * self.dt_s
        E = scipy.linalg.expm(M)
        return E[:n, :n].copy(), E[:n, n].copy(), C

    def linear_tf(self):
        """Continuous transfer function (num, den) of the linear dynamics (effective modes),
        descending powers."""
        num = np.array([1.0])
        den = np.array([1.0])
        for m in self.effective_modes:
            w = 2.0 * math.pi * m.f_n_hz
            num = np.polymul(num, [m.gain * w * w])
            den = np.polymul(den, [1.0, 2.0 * m.zeta * w, w * w])
        return num, den

    @property
    def n_hysteresis_state(self):
        """Length of the hysteresis state ``hs`` (filtered rate, then one value per play operator)."""
        return 1 + (0 if self.hysteresis is None else len(self.hysteresis.thresholds_v))

    def param_vector(self):
        hy = self.hysteresis
        n_play = 0 if hy is None else len(hy.thresholds_v)
        p = np.zeros(P_LEN + 2 * n_play)
        bw = self.bouc_wen
        p[P_ALPHA], p[P_BETA], p[P_GAMMA], p[P_D] = bw.alpha, bw.beta, bw.gamma, bw.d
        p[P_DT] = self.dt_s
        p[P_DAC_MIN], p[P_DAC_MAX] = self.dac_range_v
        p[P_DAC_LSB] = _lsb(self.dac_range_v, self.dac_bits)
        p[P_AMP_MIN], p[P_AMP_MAX] = self.amp_range_v
        p[P_AMP_SLEW] = self.amp_slew_v_per_s
        p[P_DELAY] = self.delay_samples
        p[P_CREEP_GAIN] = self.creep_gain
        p[P_CREEP_A] = math.exp(-self.dt_s / self.creep_tau_s)
        p[P_NOISE_STD] = self.noise_std_um
        p[P_SEED] = self.seed
        p[P_ADC_MIN], p[P_ADC_MAX] = self.adc_range_um
        p[P_ADC_LSB] = _lsb(self.adc_range_um, self.adc_bits)
        p[P_NX] = 2 * len(self.modes)
        if self.sensor_fault is not None:
            p[P_FAULT_KIND] = SENSOR_FAULT_KINDS[self.sensor_fault["kind"]]
            p[P_FAULT_AT] = round(self.sensor_fault["at_s"] * self.sample_rate_hz)
            p[P_FAULT_VALUE] = self.sensor_fault["value_um"]
        if self.rate_dependence is not None:
            p[P_RATE_GAIN] = self.rate_dependence.gain_s_per_v
            p[P_RATE_A] = math.exp(-self.dt_s / self.rate_dependence.tau_s)
        if hy is not None:
            p[P_HYST_KIND] = HYSTERESIS_KINDS["prandtl_ishlinskii"]
            p[P_PLAY_N] = n_play
            p[P_PLAY_DOWN] = hy.down_ratio
            p[P_PLAY_QUAD] = hy.quadratic_um_per_v2
            p[P_LEN:P_LEN + n_play] = hy.thresholds_v
            p[P_LEN + n_play:] = hy.weights_um_per_v
        return p

    def rest_output_um(self, v0):
        """Hysteresis output w at rest at voltage ``v0`` (h = 0, every play at v0)."""
        if self.hysteresis is None:
            return self.bouc_wen.d * v0
        return self.hysteresis.output(v0, np.full(len(self.hysteresis.thresholds_v), v0))

    def initial_state(self, v0_v=None):
        """State at rest with the amplifier at ``v0_v`` (default: bottom of the DAC range)."""
        v0 = self.dac_range_v[0] if v0_v is None else require_finite("v0 [V]", v0_v)
        v0 = min(max(v0, self.amp_range_v[0]), self.amp_range_v[1])
        Ad, Bd, C = self.discrete_state_space()
        nx = Ad.shape[0]
        s = np.zeros(S_X0 + nx + self.n_hysteresis_state)
        s[S_VP] = v0
        s[S_DELAY0:S_DELAY0 + MAX_DELAY_SAMPLES] = v0
        s[S_X0 + nx + 1:] = v0                      # the plays rest at v0
        w0 = self.rest_output_um(v0)
        s[S_CREEP] = self.creep_gain * w0
        s[S_X0:S_X0 + nx] = np.linalg.solve(np.eye(nx) - Ad, Bd * (w0 + s[S_CREEP]))
        return s


def _lsb(rng, bits):
    return 0.0 if bits == 0 else (rng[1] - rng[0]) / (2.0 ** bits - 1.0)


def stage_profile_path(name):
    """Path of a named profile shipped with piezo_core (``paper_stage``, ...) or a YAML path."""
    if os.path.sep in name or name.endswith((".yaml", ".yml")):
        return name
    return os.path.join(PROFILE_DIR, name + ".yaml")


def stage_profile_names():
    """Names of the profiles shipped with piezo_core."""
    return sorted(n[:-5] for n in os.listdir(PROFILE_DIR) if n.endswith(".yaml") and n != "paper_model.yaml")


def load_stage_profile(name_or_path="paper_stage", **overrides):
    """Load a stage profile YAML (top-level key ``stage``) into :class:`StageParams`.

    Raises
    ------
    PiezoValueError
        If the file is missing, unreadable or holds invalid values.
    """
    path = stage_profile_path(name_or_path)
    doc = read_yaml(path, "stage profile")
    if not isinstance(doc, dict) or not isinstance(doc.get("stage"), dict):
        raise PiezoValueError("stage profile %s needs a top-level mapping 'stage'" % path)
    d = dict(doc["stage"])
    d.update(overrides)
    return StageParams.from_dict(d)


def _merged(base, changes):
    out = dict(base)
    for k, v in changes.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_derived_profile(name_or_path, path, name, changes, why=""):
    """Write the profile ``name_or_path`` with ``changes`` merged into its ``stage`` mapping (nested
    mappings merged key by key, e.g. ``{"payload": {"payload_kg": 0.003}}``) as a profile YAML at
    ``path``, named ``name``; validated first (PiezoValueError).  Returns ``path``.  For the same
    stage in another state: a payload mounted or taken off."""
    import yaml
    src = stage_profile_path(name_or_path)
    doc = read_yaml(src, "stage profile")
    if not isinstance(doc, dict) or not isinstance(doc.get("stage"), dict):
        raise PiezoValueError("stage profile %s needs a top-level mapping 'stage'" % src)
    if not isinstance(changes, dict):
        raise PiezoValueError("profile changes must be a mapping, got %r" % (changes,))
    d = _merged(doc["stage"], dict(changes, name=name))
    StageParams.from_dict(d)
    with open(path, "w") as f:
        f.write("# %s, derived from %s%s\n" % (name, src, ": " + why if why else ""))
        yaml.safe_dump({"stage": d}, f, sort_keys=False, default_flow_style=None)
    return path


# ---- compiled per-sample primitives ------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@hot
def _splitmix64(z):
    z = z ^ (z >> np.uint64(30))
    z = z * _M1
    z = z ^ (z >> np.uint64(27))
    z = z * _M2
    return z ^ (z >> np.uint64(31))


def noise_stream(correction_id):
    """The sensor-noise stream of an experiment that runs the learned correction ``correction_id``:
    0 without one (the profile's own stream), else a 48-bit hash of the id, added to the stage's
    seed (:meth:`SimulatedStage.set_noise_stream`).  A learning trial so never sees the noise of the
    trial its correction was learned from, as on a real sensor; the simulated plant and the bridge
    target emulator (told it in START) draw from the same stream."""
    if not correction_id:
        return 0
    return int(hashlib.sha256(str(correction_id).encode()).hexdigest()[:12], 16)


@scalar
def gauss_pair(seed, j):
    """Standard normal pair j of stream ``seed`` (Marsaglia's polar method, exact Gaussian).

    Attempt a of pair j hashes counter ``32 j + a + 1`` with splitmix64; the high and low 32
    bits give the two uniforms; samples 2j and 2j + 1 take the two deviates.  A pure function
    of (seed, j).
    """
    base = np.uint64(seed) * _GOLDEN
    for a in range(32):                       # P(32 rejections) = 0.215^32: never
        z = _splitmix64(base + (np.uint64(32) * np.uint64(j) + np.uint64(a + 1)) * _GOLDEN)
        u = (float(z >> np.uint64(32)) + 0.5) * (2.0 / 4294967296.0) - 1.0
        v = (float(z & np.uint64(0xFFFFFFFF)) + 0.5) * (2.0 / 4294967296.0) - 1.0
        s = u * u + v * v
        if 0.0 < s < 1.0:
            f = math.sqrt(-2.0 * math.log(s) / s)
            return u * f, v * f
    return 0.0, 0.0


@hot
def gauss_noise(seed, k):
    """Standard normal deviate for sample ``k`` of stream ``seed`` (a pure function of both)."""
    n0, n1 = gauss_pair(seed, k // 2)
    return n0 if k % 2 == 0 else n1


@hot
def quantize(x, lo, hi, lsb):
    """Clip to [lo, hi], then round to the converter grid lo + n lsb (lsb 0: no quantisation)."""
    if x < lo:
        x = lo
    elif x > hi:
        x = hi
    if lsb > 0.0:
        x = lo + math.floor((x - lo) / lsb + 0.5) * lsb
    return x


@hot
def amplifier(v_cmd, v_prev, dv_max, v_min, v_max):
    """HV amplifier output: slew limit (dv_max per sample), then the voltage range."""
    v = v_cmd
    if v > v_prev + dv_max:
        v = v_prev + dv_max
    elif v < v_prev - dv_max:
        v = v_prev - dv_max
    if v > v_max:
        v = v_max
    elif v < v_min:
        v = v_min
    return v


@hot
def stage_position(C, x):
    """True position C x (um)."""
    acc = 0.0
    for i in range(x.shape[0]):
        acc += C[i] * x[i]
    return acc


@hot
def stage_measure(p, xpos, noise, k):
    """Strain gauge + ADC: y_k from the true position and the unit noise deviate of sample k
    (and the profile's injected sensor fault, if any, from its sample on)."""
    y = quantize(xpos + p[P_NOISE_STD] * noise, p[P_ADC_MIN], p[P_ADC_MAX], p[P_ADC_LSB])
    kind = p[P_FAULT_KIND]
    if kind != 0.0 and k >= p[P_FAULT_AT]:
        if kind == 1.0:
            return math.nan
        if kind == 2.0:
            if p[P_FAULT_HELD] == 0.0:          # the reading freezes where it is
                p[P_FAULT_VALUE] = y
                p[P_FAULT_HELD] = 1.0
            return p[P_FAULT_VALUE]
        if kind == 3.0:
            return quantize(p[P_FAULT_VALUE], p[P_ADC_MIN], p[P_ADC_MAX], p[P_ADC_LSB])
        return p[P_FAULT_VALUE]
    return y


@hot
def fill_noise(seed, k0, out, n):
    """``out[i]`` = unit noise of sample ``k0 + i`` for i < n (one Gaussian pair per two samples).

    Kernels call this once per block before their sample loop: inside the loop, the polar
    method's rejection branch would stall the loop's dependency chain (26 ns/sample instead of 7).
    """
    i = 0
    if n > 0 and (k0 & 1) == 1:
        out[0] = gauss_pair(seed, k0 >> 1)[1]
        i = 1
    while i + 1 < n:
        a, b = gauss_pair(seed, (k0 + i) >> 1)
        out[i] = a
        out[i + 1] = b
        i += 2
    if i < n:
        out[i] = gauss_pair(seed, (k0 + i) >> 1)[0]


@hot
def stage_hysteresis(p, hs, h, v, vp):
    """Hysteresis operator: amplifier voltage ``v`` (previous ``vp``) to its output w (um).

    Bouc-Wen (state h) or the play operators of a Prandtl-Ishlinskii stage (state ``hs[1:]``,
    updated in place; h is then the hysteretic part, sum(weights) v - sum(weights z)); either
    widened by ``1 + gain |dV/dt|_f`` on a rate-dependent stage (``hs[0]`` = |dV/dt|_f, V/s).
    Returns ``(h, w)``.
    """
    dv = v - vp
    rho = 1.0
    if p[P_RATE_GAIN] > 0.0:
        a = p[P_RATE_A]
        hs[0] = a * hs[0] + (1.0 - a) * abs(dv) / p[P_DT]
        rho = 1.0 + p[P_RATE_GAIN] * hs[0]
    if p[P_HYST_KIND] == 0.0:
        h = bouc_wen_h_next(h, dv, p[P_ALPHA], p[P_BETA] * rho, p[P_GAMMA] * rho)
        return h, p[P_D] * v - h
    n = int(p[P_PLAY_N])
    down = p[P_PLAY_DOWN]
    acc = 0.0
    wsum = 0.0
    for i in range(n):
        r = p[P_LEN + i] * rho
        z = hs[1 + i]
        lo = v - r
        hi = v + down * r
        if z < lo:
            z = lo
        elif z > hi:
            z = hi
        hs[1 + i] = z
        wt = p[P_LEN + n + i]
        acc += wt * z
        wsum += wt
    return wsum * v - acc, acc + p[P_PLAY_QUAD] * v * v


@hot
def stage_step(p, A, B, x, xt, ring, hs, h, vp, c, head, u):
    """Advance the stage by one sample with command ``u`` (V).

    Vector state (linear state ``x``, delay line ``ring``, hysteresis state ``hs``) is updated
    in place -- pass function-local copies in hot loops; scalar state (h, v_prev, creep, ring
    head) comes in and goes out as values.  Returns ``(h, vp, c, head)``.
    """
    uq = quantize(u, p[P_DAC_MIN], p[P_DAC_MAX], p[P_DAC_LSB])
    nd = ring.shape[0]
    if nd > 0:
        ud = ring[head]
        ring[head] = uq
        head += 1
        if head >= nd:
            head = 0
    else:
        ud = uq
    v = amplifier(ud, vp, p[P_AMP_SLEW] * p[P_DT], p[P_AMP_MIN], p[P_AMP_MAX])
    h, w = stage_hysteresis(p, hs, h, v, vp)
    a = p[P_CREEP_A]
    c = a * c + (1.0 - a) * p[P_CREEP_GAIN] * w
    w += c
    n = x.shape[0]
    if n == 4:   # the two-mode stage, unrolled
        x0, x1, x2, x3 = x[0], x[1], x[2], x[3]
        x[0] = A[0, 0] * x0 + A[0, 1] * x1 + A[0, 2] * x2 + A[0, 3] * x3 + B[0] * w
        x[1] = A[1, 0] * x0 + A[1, 1] * x1 + A[1, 2] * x2 + A[1, 3] * x3 + B[1] * w
        x[2] = A[2, 0] * x0 + A[2, 1] * x1 + A[2, 2] * x2 + A[2, 3] * x3 + B[2] * w
        x[3] = A[3, 0] * x0 + A[3, 1] * x1 + A[3, 2] * x2 + A[3, 3] * x3 + B[3] * w
    else:
        for i in range(n):
            acc = B[i] * w
            for j in range(n):
                acc += A[i, j] * x[j]
            xt[i] = acc
        for i in range(n):
            x[i] = xt[i]
    return h, v, c, head


@hot
def stage_state_load(st):
    """Views of the vector state (x, delay ring, hysteresis state) and the scalar state (k, h,
    v_prev, creep, head) of :class:`StageArrays` ``st``."""
    s = st.s
    nd = int(st.p[P_DELAY])
    nx = st.A.shape[0]
    return (s[S_X0:S_X0 + nx], s[S_DELAY0:S_DELAY0 + nd], s[S_X0 + nx:], int(s[S_K]), s[S_H], s[S_VP],
            s[S_CREEP], int(s[S_HEAD]))


@hot
def stage_state_store(s, k, h, vp, c, head):
    """Write the scalar state back (the vector state was updated in place)."""
    s[S_K] = k
    s[S_H] = h
    s[S_VP] = vp
    s[S_CREEP] = c
    s[S_HEAD] = head


@hot
def block_noise(p, k0, noise, n):
    """The unit sensor noise of samples k0 .. k0+n-1 into ``noise`` (zeros without noise)."""
    if p[P_NOISE_STD] > 0.0:
        fill_noise(int(p[P_SEED]), k0, noise, n)
    else:
        noise[:n] = 0.0


@kernel
def stage_run(st, noise, u, y_out, x_out):
    """Open-loop run of the stage alone (:class:`StageArrays` ``st``): command u (V) in;
    measurement after each sample out.

    ``noise`` is scratch of u's length; the vector state is updated in place in ``st.s``.
    """
    p, A, B, C, s, xt = st.p, st.A, st.B, st.C, st.s, st.xt
    x, ring, hs, k, h, vp, c, head = stage_state_load(st)
    n = u.shape[0]
    block_noise(p, k + 1, noise, n)
    for i in range(n):
        h, vp, c, head = stage_step(p, A, B, x, xt, ring, hs, h, vp, c, head, u[i])
        k += 1
        xpos = stage_position(C, x)
        x_out[i] = xpos
        y_out[i] = stage_measure(p, xpos, noise[i], k)
    stage_state_store(s, k, h, vp, c, head)


class SimulatedStage(StatefulBlock):
    """Stateful block of the simulated stage: command u (V) in, measured y (um) out.

    ``step(u)`` applies u for one sample and returns the measurement at the end of it
    (the start of the next sample); ``measure()`` reads the current measurement.

    Parameters
    ----------
    params : StageParams or str
        Parameters, or the name/path of a profile (default ``"paper_stage"``).
    v0_v : float, optional
        Amplifier voltage at rest after :meth:`reset` (default: bottom of the DAC range).
    """

    def __init__(self, params="paper_stage", v0_v=None):
        if isinstance(params, str):
            params = load_stage_profile(params)
        if not isinstance(params, StageParams):
            raise PiezoValueError("params must be StageParams or a profile name, got %r" % type(params).__name__)
        self.params = params
        self.v0_v = v0_v
        self.p = params.param_vector()
        self.A, self.B, self.C = params.discrete_state_space()
        self.xt = np.zeros(self.A.shape[0])   # scratch of the kernels
        self.s = self.params.initial_state(self.v0_v)
        self.reset()

    @property
    def arrays(self):
        """:class:`StageArrays` of this stage for the compiled loops (state shared, not copied)."""
        return StageArrays(self.p, self.A, self.B, self.C, self.s, self.xt)

    def reset(self):
        self.s[:] = self.params.initial_state(self.v0_v)
        self.p[P_FAULT_HELD] = 0.0             # an injected stuck sensor freezes anew

    def set_noise_stream(self, stream):
        """Draw the sensor noise from stream ``stream`` (:func:`noise_stream`; 0: the profile's own)
        from now on: the seed becomes the profile's seed + ``stream`` (mod 2**53)."""
        stream = int(stream)
        if not 0 <= stream < 2 ** 64:
            raise PiezoValueError("noise stream must be an unsigned 64-bit integer, got %d" % stream)
        self.p[P_SEED] = float((self.params.seed + stream) % 2 ** 53)

    state_attr = "s"
    sample_index = StateField("s", S_K, "index of the next sample", int)
    amplifier_voltage_v = StateField("s", S_VP, "output of the HV amplifier model now (its input scale), V")
    hysteresis_um = StateField("s", S_H, "Bouc-Wen hysteresis state h, um")

    def measure(self):
        n = gauss_noise(int(self.p[P_SEED]), self.sample_index) if self.p[P_NOISE_STD] > 0 else 0.0
        return float(stage_measure(self.p, self.true_position(), n, self.sample_index))

    def true_position(self):
        return float(stage_position(self.C, self.s[S_X0:S_X0 + self.A.shape[0]]))

    def step(self, u):
        return float(self.process(np.array([require_finite("command u [V]", u)]))[0])

    def process(self, u, return_true=False):
        u = require_finite_array("command u [V]", u, min_length=0)
        y = np.empty_like(u)
        x = np.empty_like(u)
        stage_run(self.arrays, np.empty_like(u), u, y, x)
        return (y, x) if return_true else y
