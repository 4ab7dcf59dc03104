# expect: limits.joints.max_velocity[1] | a finite number (not NaN or inf)
geometry: {l0_mm: 300.0, l1_mm: 200.0, l2_mm: 150.0, l3_mm: 170.0, l4_mm: 50.0, L_mm: 400.0}
kinematics:
  working_mode: {s1: 1, s3: 1}
  q3_row_length_mm: 150.0
  fk_max_iterations: 50
  fk_tolerance_mm: 1.0e-10
timing: {setpoint_period_s: 0.01, input_period_s: 0.1, accel_time_s: 0.25}
command:
  breakpoints: [0.1, 0.6]
  levels_mm_s: [5.0, 10.0]
  a_max_mm_s2: [30.0, 60.0]
  hysteresis: 0.05
  twist:
    enabled: false
    levels_rad_s: [0.2, 0.4]
    a_max_rad_s2: [1.2, 2.4]
initial_tip_mm: [200.0, 150.0, -100.0]
limits:
  placeholder: true
  joints:
    q1_mm: [0.0, 100.0]
    q2_mm: [-260.0, -140.0]
    q3_rad: [0.4, 1.4]
    q4_rad: [-3.1, 3.1]
    max_velocity: [50.0, .inf, 1.0, 2.0]
    max_acceleration: [500.0, 500.0, 10.0, 20.0]
  workspace:
    l_ins_mm: [230.0, 280.0]
    cone_axis: [200.0, 150.0, -100.0]
    cone_half_angle_deg: 15.0
    box_mm:
      x: [185.0, 215.0]
      y: [135.0, 165.0]
      z: [-115.0, -80.0]
watchdog: {det_warn: 0.05, det_stop: 0.02, kinematic_margin_mm: 2.0, limit_clearance_mm: 0.5,
  slowdown_time_s: 0.5, tip_deviation_mm: 0.15, input_timeout_s: 0.5, max_consecutive_overruns: 5}
loop:
  spin_margin_s: 0.0002
  send_policy: deadline
  realtime:
    enabled: auto
    fifo_priority: 80
    cpu_affinity: []
    lock_memory: true
    freeze_gc: true
drives:
  feedback_period_s: 0.002
  heartbeat_producer_s: 0.1
  master_node_id: 126
  master_heartbeat_timeout_s: 0.3
  following_error_window: [1.0, 1.0, 0.02, 0.05]
  velocity_feedforward: false
  velocity_feedback: false
  sdo_timeout_s: 0.5
  sdo_retries: 2
  boot_timeout_s: 5.0
  state_timeout_s: 2.0
  fault_reset_on_start: false
  demand_latency_syncs: 1
  feedback_stale_periods: 3
  axes:
  - name: q1
    node_id: 1
    counts_per_unit: 1000.0
    sign: 1
    offset_counts: 0
    homing: {method: 21, offset: 49.0, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0,
      timeout_s: 15.0}
  - name: q2
    node_id: 2
    counts_per_unit: 1000.0
    sign: 1
    offset_counts: 0
    homing: {method: 19, offset: -194.66, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0,
      timeout_s: 15.0}
  - name: q3
    node_id: 3
    counts_per_unit: 100000.0
    sign: 1
    offset_counts: 0
    homing: {method: 37, offset: 1.028, timeout_s: 2.0}
  - name: q4
    node_id: 4
    counts_per_unit: 100000.0
    sign: 1
    offset_counts: 0
    homing: {method: 37, offset: 0.0, timeout_s: 2.0}
bus: {interface: socketcan, channel: can0, bitrate: 1000000}
simulator:
  max_velocity: [100.0, 100.0, 3.0, 6.0]
  max_acceleration: [2000.0, 2000.0, 60.0, 120.0]
  bandwidth_hz: 30.0
  home_switch: [49.0, -194.66, 0.0, 0.0]
