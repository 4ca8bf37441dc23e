# The "paper stage": the default simulated plant. Units: V, um, Hz, s.
# Bouc-Wen and the first mode are the paper's identified values (Sect. 3.1.1, Eq. 5); the rest
# are choices the paper does not state (see README "The simulated stage").
stage:
  name: paper_stage
  sample_rate_hz: 20000.0
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}   # um/V, 1/V, 1/V, um/V
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}   # Eq. 5: w^2 = 3.62e5, 2 zeta w = 35.6
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}       # unmodelled higher mode
  delay_samples: 2             # DAC + amplifier + ADC, 100 us at 20 kHz
  creep_gain: 0.01             # 1 % slow drift towards the input level
  creep_tau_s: 1.5
  noise_std_um: 0.01           # strain gauge: 10 nm rms, ~80 nm peak-to-valley over 20k samples
  seed: 1
  dac_bits: 16
  dac_range_v: [0.0, 10.0]     # amplifier input voltage, V
  amp_range_v: [0.0, 10.0]
  amp_slew_v_per_s: 5000.0
  adc_bits: 24
  adc_range_um: [-25.0, 25.0]
