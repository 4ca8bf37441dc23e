# The paper stage without what identification cannot see: no noise, creep, delay, quantisation or
# higher mode. Used to prove identification recovers the truth exactly.
stage:
  name: paper_stage_ideal
  sample_rate_hz: 20000.0
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
  delay_samples: 0
  creep_gain: 0.0
  creep_tau_s: 1.5
  noise_std_um: 0.0
  seed: 1
  dac_bits: 0
  dac_range_v: [0.0, 10.0]
  amp_range_v: [0.0, 10.0]
  amp_slew_v_per_s: 1.0e9
  adc_bits: 0
  adc_range_um: [-25.0, 25.0]
