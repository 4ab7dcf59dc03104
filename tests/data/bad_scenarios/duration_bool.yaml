# expect: duration_s | expected a number
name: bad
description: "a broken scenario"
duration_s: false
events: []
