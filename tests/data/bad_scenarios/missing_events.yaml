# expect: events | is missing
name: bad
description: "a broken scenario"
duration_s: 1.0
