"""Control laws (AILC, ASL-PD, ILC as one form), learning memory and gain schedules.

Modules: `law` and `trace` (numba kernels), `schedule` and `trajectory` (plain Python).
Importing this package loads none of them.
"""
