# expect: events[0].deflection | expected a list of 3 (x, y, z) or 4
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - {time_s: 0.1, deflection: 0.3}
