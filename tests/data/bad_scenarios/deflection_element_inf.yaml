# expect: events[1].deflection[1] | finite number
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - {time_s: 0.1, deflection: [0.3, 0, 0]}
  - {time_s: 0.2, deflection: [0, .inf, 0]}
