"""mavform: leader/follower formation flight of PX4-style quadrotors from motion capture."""

__version__ = "0.1.0"
