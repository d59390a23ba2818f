"""rig: a hardware-in-the-loop rig for adaptive iterative learning control in task space."""

__version__ = "0.1.0"
