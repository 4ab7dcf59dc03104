# expect: duration_s | a time > 0
name: bad
description: "a broken scenario"
duration_s: 0
events: []
