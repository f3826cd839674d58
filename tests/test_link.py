"""MAVLink helpers of mavform.link that need no connection."""

import pytest

from mavform.link import vehicle_failsafe


@pytest.mark.parametrize("text, kind", [
    # PX4 and the simulator (sitl/commander/vehicle.py, sitl/autopilot/): a failsafe acted.
    ("Failsafe activated: no offboard signal", "acted"),
    ("Failsafe activated: External control lost, on-board controller holds", "acted"),
    ("Failsafe activated: no local position, switching to Descend", "acted"),
    ("Failsafe: geofence breach, holding inside", "acted"),
    ("Failsafe: geofence breach, terminating", "acted"),
    ("Failsafe: vision lost, landing", "acted"),
    ("Battery critical (6 %)", "acted"),
    ("\tFailsafe activated: flight terminated", "acted"),
    ("FAILSAFE ACTIVATED", "acted"),
    # Reported only: PX4's GF_ACTION = 1 (warn), the breach notice before an action.
    ("Geofence: x 0.83 > 0.80", "warning"),
    ("Geofence: GF_MAX_HOR_DIST 0.36 > 0.35 m", "warning"),
    ("Battery low (14 %)", "warning"),
    # Not failsafes.
    ("Crash: hard ground impact", None),
    ("Reposition is outside geofence", None),
    ("Mission: landing", None),
    ("Armed by external command", None),
    ("", None),
])
def test_vehicle_failsafe_reads_the_vehicles_words(text, kind):
    assert vehicle_failsafe(text) == kind
