"""sitl: a lightweight PX4-compatible MAVLink simulator for N quadrotors."""
