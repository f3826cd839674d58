"""The simulated commander: modes, arming and failsafes over the firmware step's rows."""
