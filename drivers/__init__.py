"""The drive layer: the drive interface, the CiA 402 master, the simulated and the ideal drives.

One protocol concept per module; README.md in this folder says what each owns and may import.
"""
