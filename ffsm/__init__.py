"""ffsm: motion planning for free-floating space manipulators (the command-line entry)."""

__version__ = "0.1.0"
