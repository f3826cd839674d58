"""Shared by every process: the model, rotations, PX4 modes, MOCAP frames, clocks and flight logs."""
