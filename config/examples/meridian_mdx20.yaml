# Worked example (docs/bring-up.md): the shipped robot on a second, different drive, the
# Meridian Motion MDX-20 (an example vendor drive; its EDS is drivers/eds/meridian_mdx20.eds).
# Only the drives section differs from config/robot.yaml.
# ATHENA parallel robot for pancreatic MIS: the robot as the bridge sees it.
#
# Defaults are the paper's case study (Section 4). Every key carries its
# unit. Validate a changed file with:  athena-hil check-config config/robot.yaml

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
  input_period_s: 0.1      # T_S: space-mouse sampling period, an integer multiple of t_s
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
  send_policy: deadline    # deadline | after_compute. The loop sends each cycle's RPDOs and SYNC
                           # when its compute is done under both (SYNC jitter = compute spread);
                           # sending at the wake-up is not built yet. The watchdog's reaction-time
                           # budget counts the deadline policy's extra period either way.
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
  heartbeat_producer_s: 0.1    # 0x1017, and the master's own heartbeat period
  master_node_id: 0x7E         # master heartbeat 0x700 + id (0x77E); not an axis node id
  master_heartbeat_timeout_s: 0.3   # 0x1016: a drive quick-stops (0x6007 = 3) without it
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
  identity: {vendor_id: 0x00000C1A, product_code: 0x00002014}   # every drive must be an MDX-20
  axes:
    # Meridian Motion MDX-20 (drivers/eds/meridian_mdx20.eds; an example drive): 2 RPDOs of 2
    # objects, 3 TPDOs of 3; vendor objects 0x2010 (loop gain), 0x2011 (peak current, mA).
    # Its position, velocity and acceleration are in encoder counts, counts/s and counts/s^2.
    - name: q1
      node_id: 1
      eds: ../../drivers/eds/meridian_mdx20.eds      # relative to this file
      counts_per_unit: 2048.0                       # 8192 counts/rev, 4 mm lead: counts/mm
      velocity_counts_per_unit: 2048.0              # 0x60B1/0x606C per mm/s
      acceleration_counts_per_unit: 2048.0          # 0x6085 per mm/s^2
      sign: 1
      offset_counts: 0
      homing: {method: 21, offset: 2.0, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0, timeout_s: 15.0}
      sdo:                                          # after the standard configuration, read back
        - {index: 0x2010, subindex: 0, value: 140}  # position loop gain
        - {index: 0x2011, subindex: 0, value: 3500} # peak current limit, mA
      pdo:                                          # the error code 0x603F with every feedback
        rpdo1: [0x6040, 0x607A]
        tpdo1: [0x6041, 0x6064]
        tpdo3: [0x603F, 0x6061]
    - name: q2
      node_id: 2
      eds: ../../drivers/eds/meridian_mdx20.eds
      counts_per_unit: 2048.0
      sign: 1
      offset_counts: 0
      homing: {method: 19, offset: -145.0, speed_switch: 20.0, speed_zero: 2.0, acceleration: 200.0, timeout_s: 15.0}
      sdo: [{index: 0x2010, subindex: 0, value: 140}, {index: 0x2011, subindex: 0, value: 3500}]
    - name: q3
      node_id: 3
      eds: ../../drivers/eds/meridian_mdx20.eds
      counts_per_unit: 130381.7                     # 8192 counts/rev x 100:1 gear: counts/rad
      sign: 1
      offset_counts: 0
      homing: {method: 37, offset: 0.9, timeout_s: 2.0}
      sdo: [{index: 0x2011, subindex: 0, value: 2000}]
    - name: q4
      node_id: 4
      eds: ../../drivers/eds/meridian_mdx20.eds
      counts_per_unit: 130381.7
      sign: 1
      offset_counts: 0
      homing: {method: 37, offset: 0.0, timeout_s: 2.0}
      sdo: [{index: 0x2011, subindex: 0, value: 2000}]

bus:                       # passed to python-can's can.Bus(...)
  interface: socketcan
  channel: can0
  bitrate: 1000000

simulator:                 # drivers/simulator.py motor model, per axis (mm or rad)
  max_velocity: [100.0, 100.0, 3.0, 6.0]
  max_acceleration: [2000.0, 2000.0, 60.0, 120.0]
  bandwidth_hz: 30.0
  # Home switch edge per axis (q1 q2 q3 q4, mm or rad), as the methods above expect it:
  # q1 (21) active at and below 2 mm, q2 (19) active at and above -145 mm; q3, q4 unused (37).
  home_switch: [2.0, -145.0, 0.0, 0.0]
