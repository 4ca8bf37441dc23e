# Parameters of every node of the graph (one file for the project's launcher and for ros2 launch).
# Keys /**/<node> apply in every namespace: the graph of each axis (namespace /x, /y) takes this file.
/**/loop_node:
  ros__parameters:
    model_file: ""                 # "" = the paper's stated model until identification publishes one
    stage_profile: paper_stage
    stage_seed: -1
    block_size: 1000               # samples per telemetry block (50 ms at 20 kHz)
    feedforward_source: inprocess  # inprocess | topic
    realtime: false
    publish_clock: true
    publish_model: true
    feedforward_timeout_s: 10.0
    min_telemetry_subscribers: 0  # the launcher sets it to the listeners it starts
    subscriber_timeout_s: 10.0
    plant: sim                     # sim | bridge
    bridge_host: 127.0.0.1
    bridge_port: 47800
    bridge_key_file: ""            # the bridge's pre-shared key (protocol v2); the launcher makes one for the emulator
    bridge_allow_v1: false         # unauthenticated protocol v1: loopback only, when explicitly allowed
    require_model_check: false     # true: close loops only on a model identified or checked against the stage (hardware)
/**/reference_node:
  ros__parameters:
    blocks_per_tick: 50
/**/feedforward_node:
  ros__parameters:
    model_file: ""
/**/monitor_node:
  ros__parameters:
    diagnostics_period_s: 1.0
/**/recorder_node:
  ros__parameters:
    bag_path: ""
    close_after_s: 2.0
/**/ident_node:
  ros__parameters:
    model_path: identified_model.yaml
    loop_delay_samples: 2
    target_phase_margin_deg: 45.0  # composite_tuned's PI, tuned on the identified model for this
    min_gain_margin_db: 6.0        # and at least this gain margin
    quiet_crossover_hz: 5.0        # composite_quiet's loop (learned references) crosses over here
    bag_dir: ""                    # record the identification experiments (replay: reidentify)
/**/learning_node:
  ros__parameters:
    correction_dir: learned        # learned corrections (.npz), by id
    trials: 10                     # learning trials after trial 0
    controller: composite
    margin: 0.2                    # convergence margin the learning bandwidth keeps
    divergence_factor: 1.5         # a trial whose e_rms is this much above the lowest so far stops learning
    saturation_patience: 2         # stage saturated at a harmonic: trials without a new best before it stops
    learn_lead_in: false           # periodic references: the lead-in learns the steady part's error, faded in
    stop_at_floor: 1.05            # periodic references: two trials in a row within this of their floor end it (0: off)
    floor_test: auto               # the floor: e_rms against the error that does not repeat, or repeatable (the
    #                                period average against its noise); auto: repeatable on the plant basis
    regularization_basis: auto     # L's regularisation: peak (max |P_S|), plant (|P|), auto (plant for composite_quiet)
    trial_timeout_s: 600.0
/**/target_emulator:
  ros__parameters:
    stage_profile: paper_stage
    stage_seed: -1
    port: 47800
    heartbeat_timeout_s: 0.5
    safe_voltage_v: 0.0
    safe_slew_v_per_s: 2000.0
    following_error_um: 6.0        # closed loop: rms over 50 ms that trips the servo off (FAULT 4); 0: off
    telemetry_samples: 200
    key_file: ""                   # the same key as loop_node.bridge_key_file
    allow_v1: false
/**/feedback_node:
  ros__parameters:
    model_file: ""
    block_size: 1000
    v0_v: 0.0
/**/plant_node:
  ros__parameters:
    stage_profile: paper_stage
    stage_seed: -1
