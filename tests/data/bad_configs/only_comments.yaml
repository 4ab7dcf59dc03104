# expect: top level | found nothing (null)
# a robot.yaml whose content was lost
# geometry:
#   l0_mm: 300.0
