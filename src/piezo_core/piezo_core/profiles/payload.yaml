# A payload on the platform: 40 g on a moving mass of 50 g lowers the first mode by sqrt(50/90)
# (95.8 Hz -> 71.4 Hz, zeta 0.0296 -> 0.0221), as a sample holder or a mirror does.  A notch and a
# G^-1 designed for the bare stage would sit at the wrong frequency; identification must find the
# mode where it is now.
stage:
  name: payload
  description: "paper stage carrying a 40 g payload (first mode 71.4 Hz)"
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
  seed: 5
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}
  payload: {moving_mass_kg: 0.05, payload_kg: 0.04}
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}
