"""The test suite: unit tests of each stage, property tests of the chain, end-to-end simulated runs.

Tests use the real parts: python-can buses (``virtual`` in process), the ``canopen``
package, pyspacemouse's own parser fed by the in-memory HID transport of
:mod:`athena_hil.sim.hid`.  Only what cannot exist on a CI machine is stood in for (a
USB device, a CAN adapter), and each test that does so says so.  ``e2e_helpers``,
``hid_fixtures``, ``hil`` (the two-process harness: a python-can-remote server on
127.0.0.1, ``athena-hil sim-drives`` and the hardware-path run as their own processes)
and ``sim_bench`` are shared helpers; ``data/`` holds the corpora of bad robot and
scenario files.  Tests may import anything in the package and the tools.
"""
