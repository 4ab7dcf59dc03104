# expect: line 5, column 1 | key 'duration_s' given twice
name: bad
description: "a broken scenario"
duration_s: 1.0
duration_s: 60.0
events:
  - {time_s: 0.1, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 0.5, deflection: [0.0, 0.0, 0.0]}
