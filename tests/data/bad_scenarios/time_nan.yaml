# expect: events[0].time_s | finite number
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - {time_s: .nan, deflection: [0.3, 0, 0]}
