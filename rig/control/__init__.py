"""Control laws (AILC, ASL-PD, ILC as one form), learning memory and gain schedules."""

from rig.control.law import control_law, learn
from rig.control.schedule import Schedule
from rig.control.trajectory import Circle

__all__ = ["Circle", "Schedule", "control_law", "learn"]
