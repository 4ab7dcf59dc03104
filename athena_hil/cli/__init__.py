"""The ``athena-hil`` command line: argument parsing, messages and exit codes.

It imports the rest of the package lazily, one subcommand at a time, so that
``athena-hil ik`` starts without loading CAN or HID libraries.  Nothing imports it
but the console script, ``python -m athena_hil`` and the fault-matrix harness.
"""
