"""Options several commands share are refused the same way everywhere: one argparse
line naming the option, exit code 2, before anything connects or flies."""

from __future__ import annotations

import pytest

from mavform.cli import main


@pytest.mark.parametrize("command", ["demo", "sitl", "leader", "follower", "mocap", "companion"])
@pytest.mark.parametrize("value", ["0", "-3", "nan", "inf", "soon"])
def test_a_bad_duration_is_one_line_and_exit_2(command, value, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--duration", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2
    assert f"mavform {command}: error: argument --duration" in err[-1]
    assert "Traceback" not in "\n".join(err)


@pytest.mark.parametrize("command", ["demo", "sitl"])
@pytest.mark.parametrize("value", ["-1", "1.5", "x"])
def test_a_bad_seed_is_one_line_and_exit_2(command, value, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--seed", value])
    assert e.value.code == 2
    assert "argument --seed" in capsys.readouterr().err.strip().splitlines()[-1]
