# Rate-dependent hysteresis: the loop widens with the scan speed, as measured on piezo stacks (the
# loop at 100-200 Hz is about twice the quasi-static one).  Bouc-Wen's beta and gamma are scaled by
# 1 + 5e-4 s/V |dV/dt| (low-passed, 20 ms): a 0-10 V sine has a loop width 1.0x (1 Hz), 1.2x (40 Hz),
# 1.6x (100 Hz), 1.9x (150 Hz) the rate-independent one.  Identification at 1 Hz sees the slow loop;
# the model is rate independent.  Otherwise the paper stage.
stage:
  name: rate_dependent
  description: "Bouc-Wen hysteresis widening with speed (x1.9 at 150 Hz), paper dynamics"
  sample_rate_hz: 20000.0
  delay_samples: 2             # DAC + amplifier + ADC, 100 us at 20 kHz
  creep_gain: 0.01             # 1 % slow drift towards the input level
  creep_tau_s: 1.5
  noise_std_um: 0.01           # strain gauge: 10 nm rms
  dac_bits: 16
  dac_range_v: [0.0, 10.0]
  amp_range_v: [0.0, 10.0]
  amp_slew_v_per_s: 5000.0
  adc_bits: 24
  adc_range_um: [-25.0, 25.0]
  seed: 3
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}
  rate_dependence: {gain_s_per_v: 5.0e-4, tau_s: 0.02}
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}
