"""A slow, obviously-correct second implementation of the loop, for tests and benchmarks.

Written from the equations, not from the kernel: plain Python floats, the notch as a
direct-form-I difference equation with explicit input/output histories, the PI as the
difference equation of ``kp + ki T/(z-1)``, the stage's ZOH matrices from
``scipy.signal.cont2discrete``, and splitmix64 in Python integers.
"""
import math

import numpy as np
import scipy.signal

MASK = (1 << 64) - 1


def splitmix64(z):
    z &= MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
    return z ^ (z >> 31)


def gauss(seed, k):
    """Marsaglia polar method on pair j = k // 2 of the splitmix64 stream (first deviate for even k)."""
    g = 0x9E3779B97F4A7C15
    j = k // 2
    base = (seed * g) & MASK
    for a in range(32):
        z = splitmix64(base + (32 * j + a + 1) * g)
        u = ((z >> 32) + 0.5) * 2.0 / 2.0 ** 32 - 1.0
        v = ((z & 0xFFFFFFFF) + 0.5) * 2.0 / 2.0 ** 32 - 1.0
        s = u * u + v * v
        if 0.0 < s < 1.0:
            f = math.sqrt(-2.0 * math.log(s) / s)
            return u * f if k % 2 == 0 else v * f
    return 0.0


def quantize(x, lo, hi, bits):
    x = min(max(x, lo), hi)
    if bits:
        lsb = (hi - lo) / (2.0 ** bits - 1.0)
        x = lo + math.floor((x - lo) / lsb + 0.5) * lsb
    return x


class RefStage:
    """Per-sample stage from StageParams, following the module docstring of piezo_core.stage."""

    def __init__(self, params, v0=None):
        self.p = params
        A, B, C = params.continuous_state_space()
        Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((A, B[:, None], C[None, :], np.zeros((1, 1))),
                                                      params.dt_s, method="zoh")
        self.Ad = Ad.tolist()
        self.Bd = Bd[:, 0].tolist()
        self.C = C.tolist()
        self.n = len(self.Bd)
        v0 = params.dac_range_v[0] if v0 is None else v0
        v0 = min(max(v0, params.amp_range_v[0]), params.amp_range_v[1])
        self.k = 0
        self.h = 0.0
        self.vp = v0
        self.rate = 0.0                      # |dV/dt| low-passed (rate-dependent stages)
        hy = params.hysteresis
        self.plays = None if hy is None else [v0] * len(hy.thresholds_v)
        w0 = params.bouc_wen.d * v0 if hy is None else sum(hy.weights_um_per_v) * v0 + hy.quadratic_um_per_v2 * v0 ** 2
        self.c = params.creep_gain * w0
        xs = np.linalg.solve(np.eye(self.n) - Ad, Bd[:, 0] * (w0 + self.c))
        self.x = xs.tolist()
        self.delay = [v0] * params.delay_samples
        self.a_creep = math.exp(-params.dt_s / params.creep_tau_s)

    def true_position(self):
        return sum(c * x for c, x in zip(self.C, self.x))

    def measure(self):
        p = self.p
        x = self.true_position()
        if p.noise_std_um > 0:
            x += p.noise_std_um * gauss(p.seed, self.k)
        return quantize(x, p.adc_range_um[0], p.adc_range_um[1], p.adc_bits)

    def advance(self, u):
        p = self.p
        u = quantize(u, p.dac_range_v[0], p.dac_range_v[1], p.dac_bits)
        if self.delay:
            self.delay.append(u)
            u = self.delay.pop(0)
        dv = p.amp_slew_v_per_s * p.dt_s
        v = min(max(u, self.vp - dv), self.vp + dv)
        v = min(max(v, p.amp_range_v[0]), p.amp_range_v[1])
        bw = p.bouc_wen
        dV = v - self.vp
        rho = 1.0
        if p.rate_dependence is not None:
            a = math.exp(-p.dt_s / p.rate_dependence.tau_s)
            self.rate = a * self.rate + (1 - a) * abs(dV) / p.dt_s
            rho = 1.0 + p.rate_dependence.gain_s_per_v * self.rate
        self.vp = v
        if self.plays is None:
            b, g = bw.beta * rho, bw.gamma * rho
            self.h = self.h + bw.alpha * dV - b * abs(dV) * self.h - g * dV * abs(self.h)
            w = bw.d * v - self.h
        else:
            hy = p.hysteresis
            for i, r in enumerate(hy.thresholds_v):
                self.plays[i] = min(max(self.plays[i], v - rho * r), v + hy.down_ratio * rho * r)
            w = sum(wt * z for wt, z in zip(hy.weights_um_per_v, self.plays)) + hy.quadratic_um_per_v2 * v * v
        self.c = self.a_creep * self.c + (1 - self.a_creep) * p.creep_gain * w
        w += self.c
        self.x = [sum(self.Ad[i][j] * self.x[j] for j in range(self.n)) + self.Bd[i] * w for i in range(self.n)]
        self.k += 1


class RefNotch:
    """Direct form I: y[k] = b0 x[k] + b1 x[k-1] + b2 x[k-2] - a1 y[k-1] - a2 y[k-2], per section."""

    def __init__(self, sos):
        self.sos = [list(map(float, r)) for r in sos]
        self.hist = [[0.0, 0.0, 0.0, 0.0] for _ in self.sos]  # x1, x2, y1, y2

    def step(self, x):
        for r, h in zip(self.sos, self.hist):
            b0, b1, b2, _, a1, a2 = r
            y = b0 * x + b1 * h[0] + b2 * h[1] - a1 * h[2] - a2 * h[3]
            h[1], h[0] = h[0], x
            h[3], h[2] = h[2], y
            x = y
        return x


class RefPI:
    """u = u_ff + kp e + I, limits (range, slew), then the integral update of the chosen anti-windup."""

    def __init__(self, kp, ki, dt, umin, umax, slew, aw, kb, u0):
        self.kp, self.ki, self.dt = kp, ki, dt
        self.umin, self.umax, self.du = umin, umax, slew * dt
        self.aw, self.kb = aw, kb
        self.integral = 0.0
        self.up = u0

    def step(self, e, uff):
        un = uff + self.kp * e + self.integral
        u = min(max(un, self.umin), self.umax)
        u = min(max(u, self.up - self.du), self.up + self.du)
        if self.aw == "back_calculation":
            self.integral += self.dt * (self.ki * e + self.kb * (u - un))
        elif self.aw == "conditional":
            if not ((un - u > 0 and e > 0) or (un - u < 0 and e < 0)):
                self.integral += self.dt * self.ki * e
        else:
            self.integral += self.dt * self.ki * e
        self.up = u
        return u


def reference_closed_loop(stage_params, sos, pi_params, r, uff, v0=None, closed=True):
    """Run the loop sample by sample; returns (u, y) lists.  PI starts bumpless at the stage's v0."""
    st = RefStage(stage_params, v0)
    notch = RefNotch(sos)
    p = pi_params
    pi = RefPI(p.kp, p.ki, p.dt_s, p.u_min_v, p.u_max_v, p.slew_rate_v_per_s, p.anti_windup, p.kb, st.vp)
    pi.integral = st.vp  # bumpless: u = kp*0 + I = v0 for zero error and zero u_ff
    us, ys = [], []
    for k in range(len(r)):
        y = st.measure()
        if closed:
            u = pi.step(notch.step(r[k] - y), uff[k])
        else:
            u = min(max(uff[k], pi.umin), pi.umax)
            u = min(max(u, pi.up - pi.du), pi.up + pi.du)
            pi.up = u
        st.advance(u)
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)
