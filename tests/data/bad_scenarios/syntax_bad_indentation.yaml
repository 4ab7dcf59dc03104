# expect: line 7, column 16 | mapping values are not allowed here
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - time_s: 0.1
     deflection: [0.3, 0, 0]
