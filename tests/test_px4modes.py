"""PX4's mode numbers, the one table both the station and the simulator read."""

import pytest

from mavform.core.px4modes import (
    MODES,
    NAMES,
    AutoSub,
    MainMode,
    custom_mode,
    mode_name,
    split_custom_mode,
)


@pytest.mark.parametrize("name, value", [
    # HEARTBEAT custom_mode of PX4 release/1.15 (px4_custom_mode.h), written out.
    ("MANUAL", 0x0001_0000), ("ALTCTL", 0x0002_0000), ("POSCTL", 0x0003_0000),
    ("ORBIT", 0x0103_0000), ("ACRO", 0x0005_0000), ("OFFBOARD", 0x0006_0000),
    ("STABILIZED", 0x0007_0000), ("TAKEOFF", 0x0204_0000), ("HOLD", 0x0304_0000),
    ("MISSION", 0x0404_0000), ("RTL", 0x0504_0000), ("LAND", 0x0604_0000),
])
def test_custom_mode_numbers_and_names(name, value):
    assert custom_mode(*MODES[name]) == value
    assert split_custom_mode(value) == MODES[name]
    assert mode_name(value) == name


def test_hold_is_auto_loiter_and_sub_modes_count_only_under_auto_and_posctl():
    assert MODES["HOLD"] == MODES["LOITER"] == (MainMode.AUTO, AutoSub.LOITER)
    assert mode_name(custom_mode(4, 3)) == "HOLD"
    assert mode_name(custom_mode(6, 9)) == "OFFBOARD"          # sub ignored
    assert mode_name(custom_mode(4, 9)) == "MODE(4,9)"
    assert mode_name(custom_mode(9, 2)) == "MODE(9,0)"
    assert all(type(m) is int and type(s) is int for m, s in MODES.values())
    assert {NAMES[ms] for ms in MODES.values()} == set(MODES) - {"LOITER"}


def test_the_simulator_shows_its_states_as_these_modes():
    from sitl import api, autopilot
    from sitl.commander.modes import BY_PX4_MODE, NAV

    assert api.MainMode is MainMode and api.AutoSub is AutoSub
    assert autopilot.custom_mode is custom_mode
    shown = {n: mode_name(custom_mode(s.main, s.sub)) for n, s in NAV.items()}
    assert shown == {"POSCTL": "POSCTL", "OFFBOARD": "OFFBOARD", "LOITER": "HOLD",
                     "MISSION": "MISSION", "TAKEOFF": "TAKEOFF", "LAND": "LAND", "RTL": "RTL",
                     "DESCEND": "LAND", "TERMINATION": "MANUAL"}
    assert BY_PX4_MODE[MODES["HOLD"]] == "LOITER" and BY_PX4_MODE[MODES["LAND"]] == "LAND"
