"""backstep: nonlinear backstepping control of electrohydraulic material testing machines."""

__version__ = "0.1.0"
