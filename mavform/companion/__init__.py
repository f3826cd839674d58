"""The companion-side controller: the paper's 1 kHz LQR beside a MAVLink autopilot."""
