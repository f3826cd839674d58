"""A fleet's stations in real time: each listens on its vehicle's PX4 port by default
(``mavform.link.api_port``, the simulator's too), and a port is one station's only."""

import os
import socket
import sys

import pytest
from netns import Loopback

from mavform.testing.broker import mosquitto_path
from mavform.testing.procs import finish, free_udp_port, spawn, stop

FLEET = os.path.join("examples", "fleet-v5.toml")
CONF = os.path.join("examples", "mosquitto.conf")

pytestmark = pytest.mark.realtime       # wall-clock processes: one at a time (conftest)


def mavform(*args, net=None):
    cmd = [sys.executable, "-m", "mavform", *args]
    return spawn(net.wrap(cmd) if net is not None else cmd)


def refused_in_one_line(proc, port: int) -> str:
    rc, out, err = finish(proc, 60)
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert f"UDP port {port} is already taken" in lines[0], err
    return lines[0]


@pytest.mark.skipif(mosquitto_path() is None, reason="needs mosquitto")
def test_fleet_station_listens_on_its_vehicles_port_and_a_second_one_is_refused(tmp_path):
    # right1 is system id 3 in the V of five: PX4 SITL instance 2 sends to 14540 + 2.
    with Loopback(tcp=[1883], udp=[14542]) as net:
        broker = spawn(net.wrap([mosquitto_path(), "-c", CONF]))
        first = None
        try:
            assert net.wait_tcp(1883), "mosquitto did not start"
            first = mavform("follower", "--fleet", FLEET, "--name", "right1", "--quiet",
                            "--connect-timeout", "60", "--log", str(tmp_path / "a"), net=net)
            banner = first.stderr.readline()
            assert "vehicle sysid 3 on udpin://127.0.0.1:14542" in banner, \
                banner + first.stderr.read() if first.poll() is not None else banner
            second = mavform("follower", "--fleet", FLEET, "--name", "right1", "--quiet",
                             "--log", str(tmp_path / "b"), net=net)
            line = refused_in_one_line(second, 14542)
            assert line.startswith("mavform follower: error: udpin://127.0.0.1:14542")
            assert first.poll() is None          # the first station is left alone
        finally:
            stop(*(p for p in (first, broker) if p is not None))


def test_a_port_another_process_shares_is_refused_before_the_bus():
    # The holder binds as pymavlink does (SO_REUSEADDR), the case a silent bind missed.
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        holder.bind(("127.0.0.1", port))
        proc = mavform("leader", "--connect", f"udpin://127.0.0.1:{port}",
                       "--bus", "mqtt://127.0.0.1:1", "--quiet")
        refused_in_one_line(proc, port)
