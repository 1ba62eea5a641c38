"""tvbtf: time-varying BTFs from dome footage to compressed packages and Blender materials."""

__version__ = "0.1.0"
