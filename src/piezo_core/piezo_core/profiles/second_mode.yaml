# A second, lightly damped mode 4.3x above the first (a mount or a flexure's bending mode), the
# situation the vendor controllers ship two notches for.  A second-order model cannot describe it:
# the fit must raise its order, and the loop needs a notch for each resonance.
stage:
  name: second_mode
  description: "paper stage with a second mode at 410 Hz (zeta 0.015)"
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
  seed: 4
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
    - {f_n_hz: 410.0, zeta: 0.015, gain: 1.0}
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}
