"""athena-hil: the hardware-in-the-loop motor bridge of ATHENA, a parallel robot for minimally
invasive pancreatic surgery.

The signal chain, and where each part lives::

    inputs/     space mouse, scripted scenario or replay        -> a deflection every T_S
    core/       command -> watchdog -> smoothing -> kinematics -> joint checks (one Cycle per tick)
    drivers/    the drive interface, the CiA 402 master over CAN, the drive simulator
    shell/      the fixed-rate loop, clock, real-time settings, recorder, the composition of a run
    cli/        the ``athena-hil`` command
    analysis/   timing and input-delay statistics of recorded runs
    sim/        simulation and test harnesses (simulated HID device, fault matrix)
    defaults/   the shipped robot files (the repository's config/)

``config`` (and ``derived``) load, validate and describe a robot file; every part may
import them.  The core imports only ``config`` and the drive events; the shell composes
the core with inputs and drivers, and takes the simulated HID device from ``sim`` for a
``--sim`` run; no other part imports ``sim``.
"""

__version__ = "0.1.0"
