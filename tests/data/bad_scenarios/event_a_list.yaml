# expect: events[0] | expected a mapping
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
  - [0.1, [0.3, 0, 0]]
