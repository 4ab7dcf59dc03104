# expect: events[0].time_s | is missing
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - {deflection: [0.3, 0, 0]}
