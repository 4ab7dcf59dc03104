"""athena-hil: hardware-in-the-loop motor bridge for the ATHENA parallel surgical robot."""

__version__ = "0.1.0"
