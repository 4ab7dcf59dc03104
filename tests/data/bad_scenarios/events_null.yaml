# expect: events | expected a list
name: bad
description: "a broken scenario"
duration_s: 1.0
events:
