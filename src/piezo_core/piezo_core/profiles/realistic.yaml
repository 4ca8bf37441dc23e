# Everything above together, as a real stage comes: asymmetric rate-dependent Prandtl-Ishlinskii
# hysteresis, a 20 g payload (first mode 80.9 Hz), a second mode at 390 Hz, the 1450 Hz mode, and a
# noisier strain gauge (15 nm rms).  None of it is of the paper's model form.
stage:
  name: realistic
  description: "play hysteresis, rate dependence, 20 g payload, second mode 390 Hz, 15 nm noise"
  sample_rate_hz: 20000.0
  delay_samples: 2
  creep_gain: 0.015
  creep_tau_s: 1.5
  noise_std_um: 0.015
  dac_bits: 16
  dac_range_v: [0.0, 10.0]
  amp_range_v: [0.0, 10.0]
  amp_slew_v_per_s: 5000.0
  adc_bits: 24
  adc_range_um: [-25.0, 25.0]
  seed: 6
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}   # unused (hysteresis below replaces it)
  hysteresis:                  # asymmetric Prandtl-Ishlinskii: 8 play operators + a quadratic term
    kind: prandtl_ishlinskii
    thresholds_v: [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.5]
    weights_um_per_v: [1.0, 0.14, 0.12, 0.10, 0.08, 0.07, 0.05, 0.04]
    down_ratio: 1.4            # thresholds going down are 1.4x those going up: asymmetric loops
    quadratic_um_per_v2: 0.012 # the loop steepens towards the top of the travel
  rate_dependence: {gain_s_per_v: 5.0e-4, tau_s: 0.02}
  payload: {moving_mass_kg: 0.05, payload_kg: 0.02}
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
    - {f_n_hz: 390.0, zeta: 0.02, gain: 1.0}
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}
