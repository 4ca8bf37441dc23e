"""Simulated piezo stage: the embedded default plant.

Signal path of one sample (the order a real stage imposes)::

    u (V, controller) -> DAC (16 bit, range, quantisation) -> loop delay (n samples)
      -> HV amplifier (voltage range, slew limit) -> V
      -> Bouc-Wen hysteresis (Eq. 1/3): w = d V - h
      -> creep (slow first-order drift, gain kappa, time constant tau): w + c
      -> linear dynamics: first mode of Eq. 5 times unmodelled higher modes (ZOH-exact)
      -> x (true position, um)
      -> strain gauge: x + white Gaussian noise (seeded, counter based) -> ADC (24 bit) -> y (um)

The controller never sees the truth: it gets ``y``.  All state lives in one float64 array
(see the ``S_*`` offsets) and every parameter in another (``P_*``), so the compiled loop
kernel of ``piezo_feedback.kernel`` and the plant target emulator run exactly this code.

The noise is a pure function of (seed, sample index): a splitmix64 hash turned into a
normal deviate by Box-Muller.  Chunked runs, state save/restore and a second run with the
same seed therefore give identical samples.
"""
import math
import os
from dataclasses import dataclass, field, asdict

import numpy as np
import scipy.linalg
import yaml
from numba import njit

from .bouc_wen import BoucWenParams, bouc_wen_h_next
from .validation import (PiezoValueError, require_finite, require_finite_array, require_in_range,
                         require_int_in_range, require_nonnegative, require_positive)

__all__ = [
    "ModeParams", "StageParams", "SimulatedStage", "load_stage_profile", "stage_profile_path",
    "stage_output", "stage_advance", "gauss_noise", "MAX_DELAY_SAMPLES", "PROFILE_DIR",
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
P_LEN = 20
# ---- state vector layout --------------------------------------------------------------
S_K, S_H, S_VP, S_CREEP, S_HEAD = 0, 1, 2, 3, 4
S_DELAY0 = 5
S_X0 = S_DELAY0 + MAX_DELAY_SAMPLES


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

    @property
    def dt_s(self):
        return 1.0 / self.sample_rate_hz

    def to_dict(self):
        d = asdict(self)
        d["modes"] = [asdict(m) for m in self.modes]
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
        """(A, B, C) of the series connection of the modes, states (q_i, q_i' / w_i)."""
        n = 2 * len(self.modes)
        A = np.zeros((n, n))
        B = np.zeros(n)
        C = np.zeros(n)
        for i, m in enumerate(self.modes):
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
        """Continuous transfer function (num, den) of the linear dynamics, descending powers."""
        num = np.array([1.0])
        den = np.array([1.0])
        for m in self.modes:
            w = 2.0 * math.pi * m.f_n_hz
            num = np.polymul(num, [m.gain * w * w])
            den = np.polymul(den, [1.0, 2.0 * m.zeta * w, w * w])
        return num, den

    def param_vector(self):
        p = np.zeros(P_LEN)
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
        return p

    def initial_state(self, v0_v=None):
        """State at rest with the amplifier at ``v0_v`` (default: bottom of the DAC range)."""
        v0 = self.dac_range_v[0] if v0_v is None else require_finite("v0 [V]", v0_v)
        v0 = min(max(v0, self.amp_range_v[0]), self.amp_range_v[1])
        Ad, Bd, C = self.discrete_state_space()
        nx = Ad.shape[0]
        s = np.zeros(S_X0 + nx)
        s[S_VP] = v0
        s[S_DELAY0:S_DELAY0 + MAX_DELAY_SAMPLES] = v0
        w0 = self.bouc_wen.d * v0
        s[S_CREEP] = self.creep_gain * w0
        s[S_X0:] = np.linalg.solve(np.eye(nx) - Ad, Bd * (w0 + s[S_CREEP]))
        return s


def _lsb(rng, bits):
    return 0.0 if bits == 0 else (rng[1] - rng[0]) / (2.0 ** bits - 1.0)


def stage_profile_path(name):
    """Path of a named profile shipped with piezo_core (``paper_stage``, ...) or a YAML path."""
    if os.path.sep in name or name.endswith((".yaml", ".yml")):
        return name
    return os.path.join(PROFILE_DIR, name + ".yaml")


def load_stage_profile(name_or_path="paper_stage", **overrides):
    """Load a stage profile YAML (top-level key ``stage``) into :class:`StageParams`.

    Raises
    ------
    PiezoValueError
        If the file is missing, unreadable or holds invalid values.
    """
    path = stage_profile_path(name_or_path)
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except OSError as exc:
        raise PiezoValueError("cannot read stage profile %s: %s" % (path, exc)) from None
    except yaml.YAMLError as exc:
        raise PiezoValueError("stage profile %s is not valid YAML: %s" % (path, exc)) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("stage"), dict):
        raise PiezoValueError("stage profile %s needs a top-level mapping 'stage'" % path)
    d = dict(doc["stage"])
    d.update(overrides)
    return StageParams.from_dict(d)


# ---- compiled per-sample primitives ------------------------------------------------------
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


@njit(cache=True, inline="always")
def _splitmix64(z):
    z = z ^ (z >> np.uint64(30))
    z = z * _M1
    z = z ^ (z >> np.uint64(27))
    z = z * _M2
    return z ^ (z >> np.uint64(31))


@njit(cache=True)
def gauss_noise(seed, k):
    """Standard normal deviate for sample ``k`` of stream ``seed`` (pure function)."""
    base = np.uint64(seed) * _GOLDEN
    i = np.uint64(2) * np.uint64(k)
    a = _splitmix64(base + (i + np.uint64(1)) * _GOLDEN)
    b = _splitmix64(base + (i + np.uint64(2)) * _GOLDEN)
    u1 = (float(a >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)
    u2 = float(b >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@njit(cache=True, inline="always")
def _quantize(x, lo, hi, lsb):
    if x < lo:
        x = lo
    elif x > hi:
        x = hi
    if lsb > 0.0:
        x = lo + math.floor((x - lo) / lsb + 0.5) * lsb
    return x


@njit(cache=True)
def stage_output(p, C, s):
    """Measured position y_k (um) for the current state: sensor noise + ADC, no state change."""
    nx = int(p[P_NX])
    x = 0.0
    for i in range(nx):
        x += C[i] * s[S_X0 + i]
    if p[P_NOISE_STD] > 0.0:
        x += p[P_NOISE_STD] * gauss_noise(int(p[P_SEED]), int(s[S_K]))
    return _quantize(x, p[P_ADC_MIN], p[P_ADC_MAX], p[P_ADC_LSB])


@njit(cache=True)
def stage_true_position(C, s, nx):
    x = 0.0
    for i in range(nx):
        x += C[i] * s[S_X0 + i]
    return x


@njit(cache=True)
def stage_advance(p, A, B, s, u, xtmp):
    """Apply command ``u`` (V) for one sample; returns the amplifier output V (V).

    ``xtmp`` is scratch of length nx (no allocation per sample).
    """
    dt = p[P_DT]
    # DAC
    uq = _quantize(u, p[P_DAC_MIN], p[P_DAC_MAX], p[P_DAC_LSB])
    # loop delay (ring buffer)
    nd = int(p[P_DELAY])
    if nd > 0:
        head = int(s[S_HEAD])
        ud = s[S_DELAY0 + head]
        s[S_DELAY0 + head] = uq
        head += 1
        if head >= nd:
            head = 0
        s[S_HEAD] = head
    else:
        ud = uq
    # amplifier: slew limit, then range
    vp = s[S_VP]
    dvmax = p[P_AMP_SLEW] * dt
    v = ud
    if v > vp + dvmax:
        v = vp + dvmax
    elif v < vp - dvmax:
        v = vp - dvmax
    if v > p[P_AMP_MAX]:
        v = p[P_AMP_MAX]
    elif v < p[P_AMP_MIN]:
        v = p[P_AMP_MIN]
    # Bouc-Wen
    h = bouc_wen_h_next(s[S_H], v - vp, p[P_ALPHA], p[P_BETA], p[P_GAMMA])
    s[S_H] = h
    s[S_VP] = v
    w = p[P_D] * v - h
    # creep
    c = p[P_CREEP_A] * s[S_CREEP] + (1.0 - p[P_CREEP_A]) * p[P_CREEP_GAIN] * w
    s[S_CREEP] = c
    w = w + c
    # linear dynamics x+ = A x + B w
    nx = int(p[P_NX])
    for i in range(nx):
        acc = B[i] * w
        for j in range(nx):
            acc += A[i, j] * s[S_X0 + j]
        xtmp[i] = acc
    for i in range(nx):
        s[S_X0 + i] = xtmp[i]
    s[S_K] = s[S_K] + 1.0
    return v


@njit(cache=True)
def _stage_process(p, A, B, C, s, u, y_out, x_out, xtmp):
    nx = int(p[P_NX])
    for k in range(u.shape[0]):
        stage_advance(p, A, B, s, u[k], xtmp)
        y_out[k] = stage_output(p, C, s)
        x_out[k] = stage_true_position(C, s, nx)


class SimulatedStage:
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
        self._xtmp = np.zeros(self.A.shape[0])
        self.reset()

    def reset(self):
        self.s = self.params.initial_state(self.v0_v)

    def get_state(self):
        return self.s.copy()

    def set_state(self, state):
        state = require_finite_array("stage state", state)
        if state.shape != self.s.shape:
            raise PiezoValueError("stage state must have %d values, got %d" % (self.s.size, state.size))
        self.s[:] = state

    @property
    def sample_index(self):
        return int(self.s[S_K])

    def measure(self):
        return float(stage_output(self.p, self.C, self.s))

    def true_position(self):
        return float(stage_true_position(self.C, self.s, self.A.shape[0]))

    def step(self, u):
        return float(self.process(np.array([require_finite("command u [V]", u)]))[0])

    def process(self, u, return_true=False):
        u = require_finite_array("command u [V]", u, min_length=0)
        y = np.empty_like(u)
        x = np.empty_like(u)
        _stage_process(self.p, self.A, self.B, self.C, self.s, u, y, x, self._xtmp)
        return (y, x) if return_true else y
