"""aero-rt: a real-time DNRC controller service for the Quanser AERO.

Importing this package is cheap: subpackages pull in heavy dependencies (zmq, rerun) only
when used.
"""

__version__ = "0.1.0"
