# expect: initial_tip_mm[1] | expected a number
name: bad
description: "a broken scenario"
duration_s: 1.0
initial_tip_mm: [200.0, 'y', -100.0]
events:
  - {time_s: 0.1, deflection: [0.3, 0, 0]}
