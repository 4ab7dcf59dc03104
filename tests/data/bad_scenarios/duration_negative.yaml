# expect: duration_s | a time > 0
name: bad
description: "a broken scenario"
duration_s: -1.0
events: []
