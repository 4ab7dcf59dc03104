# expect: top level | a list
- {time_s: 0.1, deflection: [0.3, 0, 0]}
