# ATHENA low-latency profile: the paper's robot.yaml with the space mouse read every
# cycle (T_S = t_s = 10 ms instead of 100 ms), everything else unchanged.
#
# The paper samples the mouse every T_S = 100 ms, so its input delay is d_I >= T_S
# (Note 2).  Here every cycle reads the newest report; the smoother plans a
# transition whenever the mapped level changes, with the same rules and
# guarantees (|a| <= a_max of the levels involved; the new level reached exactly
# dt after the sample, or a whole number of ticks later for the reversals that the
# paper's config stretches too; no drift; Note 1 dt > T_S holds: 0.25 s > 0.01 s).
# Measured input delay: docs/performance.md.  Validate with:
#   athena-hil check-config config/profiles/low-latency.yaml

geometry:                  # the paper's Section 4
  l0_mm: 300.0
  l1_mm: 200.0
  l2_mm: 150.0
  l3_mm: 170.0
  l4_mm: 50.0
  L_mm: 400.0              # instrument length

kinematics:
  working_mode:            # see docs/kinematics.md
    s1: 1                  # +1: q1 >= q2
    s3: 1                  # +1: q3 = asin(D/2l2) - atan2(b, a)
  # det(A) has a q3 row in rad/mm; it is scaled by this length to make the
  # determinant dimensionless (docs/kinematics.md).
  q3_row_length_mm: 150.0
  fk_max_iterations: 50
  fk_tolerance_mm: 1.0e-10

timing:
  setpoint_period_s: 0.01  # t_s: setpoint/SYNC period (100 Hz)
  input_period_s: 0.01     # T_S = t_s: the space mouse is read every cycle (the paper: 0.1)
  accel_time_s: 0.25       # dt: constant acceleration time of every transition (Note 1: dt > T_S)

command:                   # the paper's Definition 1, per Cartesian axis
  breakpoints: [0.1, 0.6]  # |deflection| at which level j starts; below the first: 0
  levels_mm_s: [5.0, 10.0]
  a_max_mm_s2: [30.0, 60.0]
  hysteresis: 0.05         # |deflection| band around each breakpoint (0 = the paper's mapping)
  twist:                   # optional q4 channel (space-mouse twist -> instrument roll)
    enabled: false
    levels_rad_s: [0.2, 0.4]
    a_max_rad_s2: [1.2, 2.4]

initial_tip_mm: [200.0, 150.0, -100.0]   # X0

# PLACEHOLDER LIMITS: chosen to contain the paper's Table 1 run with margin.
# Replace with the real robot's values before any use on hardware.
limits:
  placeholder: true
  joints:
    q1_mm: [0.0, 100.0]
    q2_mm: [-260.0, -140.0]
    q3_rad: [0.40, 1.40]
    q4_rad: [-3.1, 3.1]
    max_velocity: [50.0, 50.0, 1.0, 2.0]           # dq1_mm_s, dq2_mm_s, dq3_rad_s, dq4_rad_s
    max_acceleration: [500.0, 500.0, 10.0, 20.0]   # mm/s2, mm/s2, rad/s2, rad/s2
  workspace:
    l_ins_mm: [230.0, 280.0]          # insertion depth range
    cone_axis: [200.0, 150.0, -100.0] # cone around the RCM: axis direction (normalised on load)
    cone_half_angle_deg: 15.0
    box_mm:                           # optional; remove the key for no box
      x: [185.0, 215.0]
      y: [135.0, 165.0]
      z: [-115.0, -80.0]

watchdog:
  det_warn: 0.05           # normalised |det A| below which speed is scaled down
  det_stop: 0.02           # normalised |det A| below which the robot stops
  kinematic_margin_mm: 2.0 # stop this far before a reachability boundary
  limit_clearance_mm: 0.5  # come to rest at least this far (tip) inside workspace and joint limits
  slowdown_time_s: 0.5     # near a boundary: approach speed <= remaining distance / this
  tip_deviation_mm: 0.15   # the drives' measured tip may lag the commanded one by this;
                           # beyond it a drive does not follow (docs/safety.md)
  input_timeout_s: 0.5     # no input report for this long while deflected: fault
  max_consecutive_overruns: 5

loop:
  spin_margin_s: 0.0002    # sleep until deadline - margin, then spin
  send_policy: deadline    # deadline: each wake-up first sends the RPDOs and SYNC the cycle before
                           # computed, then computes (SYNC jitter = wake-up jitter; one t_s more
                           # latency, counted in stats, the following checks and the watchdog's
                           # reaction time). after_compute: send when the compute is done.
  realtime:                # docs/performance.md section 6: what each setting and priority is for
    enabled: auto          # auto: try all, one stderr line if not permitted; true: each failure
                           # is a problem in summary.json; false: try none
    fifo_priority: 80      # SCHED_FIFO of the loop's thread
    # Optional, SCHED_FIFO of what the cycle depends on (defaults relative to fifo_priority):
    #   simulator_priority     the in-process drive simulator's thread (fifo_priority - 1)
    #   bus_receive_priority   python-can receive (Notifier) threads (fifo_priority + 1)
    #   recorder_priority      the recorder's writer process and the can.log writer thread
    #                          (fifo_priority // 2, at most fifo_priority and simulator_priority)
    #   simulator_on_loop_cpu  the simulator's thread and the loop's on one CPU (true)
    cpu_affinity: []       # the loop's thread; e.g. [3] for an isolated core
    lock_memory: true      # mlockall(MCL_CURRENT | MCL_FUTURE)
    freeze_gc: true        # gc.freeze() + gc.disable() for the run

drives:
  feedback_period_s: 0.002     # TPDOs come every n-th SYNC, n = ceil(this / t_s)
  heartbeat_producer_s: 0.1    # 0x1017
  following_error_window: [1.0, 1.0, 0.02, 0.05]   # 0x6065, in axis units (mm, mm, rad, rad)
  velocity_feedforward: false  # RPDO2: 0x60B1 from Q-dot
  velocity_feedback: false     # TPDO2: 0x606C velocity actual with the feedback
  sdo_timeout_s: 0.5           # an SDO transfer without an answer within this is repeated,
  sdo_retries: 2               # this many times (a lost answer costs one sdo_timeout_s)
  boot_timeout_s: 5.0          # wait this long for every node's boot-up message or SDO answer
  state_timeout_s: 2.0         # per CiA 402 transition (commutation, brake release take time)
  fault_reset_on_start: false  # true: reset a drive found in FAULT at start (run --fault-reset)
  demand_latency_syncs: 1      # following check: target of SYNC k - 1 against feedback of SYNC k
  feedback_stale_periods: 3    # no feedback for more than this many feedback periods: FEEDBACK_STALE, quick stop
  # identity: {vendor_id: 0x0000009A, product_code: 0x00030924}   # 0x1018 every drive must report
  axes:
    - {name: q1, node_id: 1, counts_per_unit: 1000.0,   sign: 1, offset_counts: 0,    # counts/mm
       homing: {method: 21, offset: 49.0, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0, timeout_s: 15.0}}
    - {name: q2, node_id: 2, counts_per_unit: 1000.0,   sign: 1, offset_counts: 0,    # counts/mm
       homing: {method: 19, offset: -194.66, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0, timeout_s: 15.0}}
    - {name: q3, node_id: 3, counts_per_unit: 100000.0, sign: 1, offset_counts: 0,    # counts/rad
       homing: {method: 37, offset: 1.028, timeout_s: 2.0}}
    - {name: q4, node_id: 4, counts_per_unit: 100000.0, sign: 1, offset_counts: 0, homing: {method: 37, offset: 0.0, timeout_s: 2.0}}   # counts/rad

bus:                       # passed to python-can's can.Bus(...)
  interface: socketcan
  channel: can0
  bitrate: 1000000

simulator:                 # drivers/simulator.py motor model, per axis (mm or rad)
  max_velocity: [100.0, 100.0, 3.0, 6.0]
  max_acceleration: [2000.0, 2000.0, 60.0, 120.0]
  bandwidth_hz: 30.0
  home_switch: [49.0, -194.66, 0.0, 0.0]    # as the default (robot.yaml)
