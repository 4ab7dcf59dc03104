# expect: top level | a mapping of sections
robot
