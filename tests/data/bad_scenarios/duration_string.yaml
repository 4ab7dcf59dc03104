# expect: duration_s | expected a number
name: bad
description: "a broken scenario"
duration_s: 3 s
events: []
