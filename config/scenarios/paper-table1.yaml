# The paper, Section 4, Table 1: the eight stages as scripted space-mouse deflections.
# Mapping (Definition 1, robot.yaml command): 0.3 -> v1 = 5 mm/s, 0.8 -> v2 = 10 mm/s.
# Both sit mid-band, far from the breakpoints 0.1 / 0.6, so hysteresis does not change them.
name: paper-table1
description: "The paper's Table 1: x at v1 for 0.6 s, y at v1 for 0.4 s, z at v1 then v2 (stage 7 arrives mid-transition)"
duration_s: 3.0
initial_tip_mm: [200.0, 150.0, -100.0]   # X0
events:
  - {time_s: 0.1, deflection: [0.3, 0.0, 0.0]}   # stage 1: [v1, 0, 0]
  - {time_s: 0.4, deflection: [0.3, 0.0, 0.0]}   # stage 2: [v1, 0, 0] (no change: a sample that must not replan)
  - {time_s: 0.7, deflection: [0.0, 0.0, 0.0]}   # stage 3: rest
  - {time_s: 1.0, deflection: [0.0, 0.3, 0.0]}   # stage 4: [0, v1, 0]
  - {time_s: 1.4, deflection: [0.0, 0.0, 0.0]}   # stage 5: rest
  - {time_s: 1.8, deflection: [0.0, 0.0, 0.3]}   # stage 6: [0, 0, v1]
  - {time_s: 1.9, deflection: [0.0, 0.0, 0.8]}   # stage 7: [0, 0, v2], 0.1 s into stage 6's transition
  - {time_s: 2.3, deflection: [0.0, 0.0, 0.0]}   # stage 8: rest
