"""The functional core: the stages of the signal chain, pure and deterministic.

In chain order::

    command      deflection -> velocity levels with hysteresis (the paper's Def. 1)
    watchdog     boundary margins, comfort scaling, the stop guarantee, supervision
    smoothing    segmented S-curves (the paper's Eq. 7/8)
    kinematics   IKM, A and its derivative (the paper's Section 2)
    cycle        the composition of the stages above for one tick

Nothing here does I/O, reads a clock or talks to CAN.  These modules import only
each other, :mod:`athena_hil.config` and the drive *events* of
:mod:`athena_hil.drivers.base` (the watchdog's reaction table names them).
"""
