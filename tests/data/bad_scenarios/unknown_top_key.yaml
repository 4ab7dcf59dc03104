# expect: speed | known keys here
name: bad
description: "a broken scenario"
duration_s: 1.0
speed: 3
events:
  - {time_s: 0.1, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 0.5, deflection: [0.0, 0.0, 0.0]}
