"""Analysis of recorded runs: timing jitter and input-delay statistics (``athena-hil stats``).

It reads the files that a run leaves (:mod:`athena_hil.shell.recorder` defines them)
and never imports the loop or the drives.
"""
