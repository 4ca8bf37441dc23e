# The paper's stated model and controller (Sects. 3.1-3.3), for use before any identification.
# Campaign runs identify their own model on the simulated stage; this file is never their source.
schema_version: 1
model_version: 0
source: "paper (Eqs. 5, 8, 9; Sect. 3.1.1)"
sample_rate_hz: 20000.0
loop_delay_samples: 2
bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0, fitness: 0.02}
linear: {num: [362000.0], den: [1.0, 35.6, 362000.0], f_n_hz: 95.758, zeta: 0.029585}
inverse: {method: exact, epsilon_s: 1.0e-4, preview_samples: 2.5}
notches:
  - {zeta_n: 0.03, f_n_hz: 95.76, zeta_d: 0.39, f_d_hz: 135.0}   # k defaults to (f_d/f_n)^2
pi: {kp: 0.73, ki: 280.0}
pi_without_notch: {kp: 0.73, ki: 20.0}
anti_windup: {mode: conditional, kb: 0.0}
limits: {u_min_v: 0.0, u_max_v: 10.0, slew_rate_v_per_s: 10000.0}
