# expect: initial_tip_mm | exactly 3 numbers
name: bad
description: "a broken scenario"
duration_s: 1.0
initial_tip_mm: [200.0, 150.0]
events:
  - {time_s: 0.1, deflection: [0.3, 0, 0]}
