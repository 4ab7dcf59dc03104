# expect: top level | found nothing (null)
# events:
#   - {time_s: 0.1, deflection: [0.3, 0, 0]}
