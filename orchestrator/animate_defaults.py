"""The defaults of ``coopcl animate`` and ``animate_run``, in one place that the command line's help reads
without importing the animation (numpy, the figures' columns) for every command.

Must not: import anything.
"""
DEFAULTS = {"fps": 25, "speed": 1.0, "start": 0.0, "duration": None, "size": (960, 540)}
