# expect: events | expected a list
name: bad
description: "a broken scenario"
duration_s: 1.0
events: {time_s: 0.1, deflection: [0.3, 0, 0]}
