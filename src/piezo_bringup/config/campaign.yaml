# The paper's experiment campaign (Sects. 3-4) on the simulated stage. Amplitudes and offsets are
# not stated in the paper: these are the project's choices (see the report).
stage_profile: paper_stage
offset_um: 6.0                 # every reference runs around this position
sine_amplitude_um: 2.0         # single sines (Table 1 40 Hz; Table 2 20/50/70 Hz)
multisine_amplitude_um: 0.5    # each of the five components of the 10..50 Hz multisine
ramp_s: 0.2                    # lead-in from rest: offset ramp ...
fade_s: 0.1                    # ... then the oscillation fades in
settle_s: 0.5                  # excluded from the metrics
measure_s: 1.0                 # the metrics window: the last 1 s = 20000 samples
hysteresis_check_hz: 1.0
controllers: [pi, pi_notch, composite, composite_tuned]
loop_node:                     # loop-node parameters of the campaign's graph
  # The sensor guard's range is the whole ADC range here (default: 0.4 % inside it): the paper's
  # no-notch `pi` limit-cycles in the discrete loop and drives the reading to the ADC rail; the
  # default guard trips on that (at about sample 14,800), as it would on hardware, and Table 1 needs
  # the row.  NaN/inf and stuck readings still trip.  For the same row the following-error guard
  # is off here (the loop node's default, 6 um rms over 50 ms, trips it 0.15 s into the 40 Hz sine),
  # and so is the growth guard (its default trips it 0.5-0.6 s in, at 1.7-2.7 um rms); the
  # beyond-the-paper graphs run with both on (beyond.loop_node).
  sensor_min_um: -25.0
  sensor_max_um: 25.0
  following_error_um: 0.0
  growth_factor: 0.0
  # Close a loop only on a model measured against the stage: its identification through the graph,
  # or the model check of a stage run on a model identified before (beyond: payload_stale*).
  require_model_check: true
references:
  - {name: sine_40hz, kind: sine, frequencies_hz: [40.0], table: 1}
  - {name: multisine_10_50hz, kind: multisine, frequencies_hz: [10.0, 20.0, 30.0, 40.0, 50.0], table: 1}
  - {name: sine_20hz, kind: sine, frequencies_hz: [20.0], table: 2}
  - {name: sine_50hz, kind: sine, frequencies_hz: [50.0], table: 2}
  - {name: sine_70hz, kind: sine, frequencies_hz: [70.0], table: 2}
paper:                         # Tables 1-2: e_pv / e_rms in um, "PI" is the high-gain PI with the notch
  sine_40hz: {pi_notch: [0.361, 0.116], composite: [0.216, 0.068]}
  multisine_10_50hz: {pi_notch: [0.386, 0.078], composite: [0.225, 0.045]}
  sine_20hz: {pi_notch: [0.409, 0.137], composite: [0.205, 0.064]}
  sine_50hz: {pi_notch: [0.513, 0.190], composite: [0.267, 0.083]}
  sine_70hz: {pi_notch: [0.593, 0.189], composite: [0.281, 0.088]}
paper_loop_analysis:           # Figs. 10-11
  without_notch: {phase_margin_deg: 4.0, bandwidth_hz: 2.3}
  with_notch: {phase_margin_deg: 39.0, bandwidth_hz: 72.0}
beyond:                        # beyond the paper (piezo_bringup.beyond)
  loop_node:                   # over the campaign's loop_node parameters above
    following_error_um: 6.0    # the loop node's default: an unstable loop trips, servo off, ramped to 0 V
    growth_factor: 2.0         # the loop node's default: one that diverges slowly trips while its error is small
  # A stage run on a model identified in another state is checked first (Session.check_model, in
  # open loop); a controller whose loop the check finds beyond its tolerance is refused there
  # (refuse), or run anyway, for its guard to trip (warn).
  model_check: refuse
  settle_s: 0.5                # after the lead-in; the metrics window is the rest
  measure_s: 1.0
  # after learning, each learned reference is also run this long (s) on its best correction, which
  # the loop continues periodically past the learned run (piezo_core.learned): a scan learned on
  # 1.8 s trials holds for minutes (0: no long scans)
  scan_s: 20.0
  controllers: [pi_notch, composite, composite_tuned]
  # every periodic reference is learned under each of these: composite (its loop crosses over at
  # 140-170 Hz) and composite_quiet (the same feed-forward, the loop at 5 Hz: the learned
  # feed-forward makes the motion, and next to none of the sensor noise reaches the stage)
  learning_controllers: [composite, composite_quiet]
  references:
    - {name: sine_40hz, kind: sine, frequency_hz: 40.0, amplitude: 2.0}
    - {name: sine_100hz, kind: sine, frequency_hz: 100.0, amplitude: 2.0}
    - {name: sine_150hz, kind: sine, frequency_hz: 150.0, amplitude: 2.0}
    - {name: multisine_10_50hz, kind: multisine, frequencies_hz: [10.0, 20.0, 30.0, 40.0, 50.0],
       amplitudes: [0.5, 0.5, 0.5, 0.5, 0.5]}
    # Rasters turn around over 25 % of each period (75 % linear): at 50 Hz on `realistic` (81 Hz
    # first mode, 4th-order G^-1) a 20 % turnaround needs more slew than its 5000 V/s amplifier has
    # (the command rides the 10000 V/s limit at every turnaround; unlimited it peaks near 18000 V/s).
    - {name: raster_25hz, kind: raster, frequency_hz: 25.0, amplitude: 2.0, turnaround_fraction: 0.25}
    - {name: raster_50hz, kind: raster, frequency_hz: 50.0, amplitude: 2.0, turnaround_fraction: 0.25}
    - {name: step_2um, kind: step, amplitude: 2.0, transition_s: 0.005}   # a quintic smooth step over 5 ms
  modes:
    quick:                     # make run: one stage, a few references (about a minute here)
      stages: [realistic]
      references: [sine_40hz, multisine_10_50hz, raster_50hz, step_2um]
      trials: 5
      identify: {swarm_size: 20, iterations: 25, noise_duration_s: 4.0, nperseg: 16384}
    full:                      # make run RUN_ARGS="--beyond full"
      stages:
        - paper_stage
        - play_hysteresis
        - rate_dependent
        - second_mode
        - payload              # 40 g, identified as it is: identification finds the mode where it is
        # The paper stage identified bare, then a 3 g sample mounted without identifying again: the
        # first mode moves 95.8 -> 93.0 Hz (-2.9 %), inside what the loops tolerate (the bare
        # model says -6.7 % for composite's PI, -3.7 % for composite_tuned's; the simulated stage
        # agrees: composite_tuned holds 3.5 g and trips at 4 g, pi_notch holds 7 g and trips at
        # 7.5 g), so the notch and G^-1 are detuned but the loops stable: learning must beat a stale
        # model.
        - name: payload_stale
          profile: payload
          identified_with: {payload: {payload_kg: 0.0}}
          runs_with: {payload: {payload_kg: 0.003}}
          why: "a 3 g sample mounted after identification (first mode -2.9 %)"
        # 5 g: the first mode -4.7 % (91.3 Hz), composite_tuned's loop past its tolerance (the model
        # check refuses it; with model_check: warn its growth guard trips it), composite's
        # within: what learning had diverged on before it learnt the lead-in from what repeats
        # (docs/beyond.md, "Learning from a stale model").
        - name: payload_stale_5g
          profile: payload
          identified_with: {payload: {payload_kg: 0.0}}
          runs_with: {payload: {payload_kg: 0.005}}
          why: "a 5 g sample mounted after identification (first mode -4.7 %)"
        - realistic
      references: all
      trials: 10
      identify: {}
