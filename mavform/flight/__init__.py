"""The flight code shared by the firmware step and the companion: shaper, LQR, mixer."""
