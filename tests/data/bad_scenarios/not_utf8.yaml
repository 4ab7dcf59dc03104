# expect: line 3, column 26 | not UTF-8
name: bad
description: "a broken scénario"
duration_s: 1.0
events:
  - {time_s: 0.1, deflection: [0.3, 0.0, 0.0]}
  - {time_s: 0.5, deflection: [0.0, 0.0, 0.0]}
