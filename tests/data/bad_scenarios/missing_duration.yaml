# expect: duration_s | is missing
name: bad
description: "a broken scenario"
events:
  - {time_s: 0.1, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 0.5, deflection: [0.0, 0.0, 0.0]}
