"""Input sources: the space mouse, scripted scenarios and the replay of a recorded run.

Each source answers one :class:`~athena_hil.inputs.sources.InputSample` per input
period.  The sources import the configuration only; the simulated HID device that
feeds the space-mouse path in tests lives in :mod:`athena_hil.sim`, which imports
this package, never the reverse.
"""
