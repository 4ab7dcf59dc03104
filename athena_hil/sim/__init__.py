"""Simulation and test harnesses: the simulated space-mouse HID device and the fault matrix.

A module here may import what it simulates or exercises (inputs, the shell, the
CLI, the drivers); nothing outside this package and the tests imports it, except
where a command line option asks for a simulated device.
"""
