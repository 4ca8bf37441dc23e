# Hysteresis that is not of Bouc-Wen form: an asymmetric Prandtl-Ishlinskii operator (play operators
# with thresholds that differ going up and down, plus a quadratic term).  Real stacks show such
# asymmetric, "pointed" loops that a symmetric Bouc-Wen can only approximate: the identified Bouc-Wen
# leaves a shape error (about 10 % loop width at 1 Hz, 0-10 V, against 4 % for paper_stage) that H^-1
# cannot remove.  The linear part is the paper stage's.
stage:
  name: play_hysteresis
  description: "asymmetric Prandtl-Ishlinskii hysteresis (not Bouc-Wen), paper dynamics"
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
  seed: 2
  bouc_wen: {alpha: 0.78, beta: 0.009, gamma: 0.007, d: 2.0}   # unused (hysteresis below replaces it)
  hysteresis:                  # asymmetric Prandtl-Ishlinskii: 8 play operators + a quadratic term
    kind: prandtl_ishlinskii
    thresholds_v: [0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.5]
    weights_um_per_v: [1.0, 0.14, 0.12, 0.10, 0.08, 0.07, 0.05, 0.04]
    down_ratio: 1.4            # thresholds going down are 1.4x those going up: asymmetric loops
    quadratic_um_per_v2: 0.012 # the loop steepens towards the top of the travel
  modes:
    - {f_n_hz: 95.758, zeta: 0.029585, gain: 1.0}
    - {f_n_hz: 1450.0, zeta: 0.04, gain: 1.0}
