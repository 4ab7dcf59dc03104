# expect: events[0].deflection[3] | in [-1, 1]
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - {time_s: 0.1, deflection: [0, 0, 0, 2]}
