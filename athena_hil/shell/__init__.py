"""The imperative shell: the fixed-rate loop, the clock, real-time settings, the recorder
and the composition of a run.

The shell owns time, threads, processes and files.  It composes the core's cycle
(:mod:`athena_hil.core.cycle`) with an input source (:mod:`athena_hil.inputs`) and a
set of drives (:mod:`athena_hil.drivers`); it implements no stage itself.  It may
import everything but the CLI and the simulation harnesses.
"""
