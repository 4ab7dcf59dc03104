# expect: duration_s | finite number
name: bad
description: "a broken scenario"
duration_s: .inf
events: []
