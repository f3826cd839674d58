"""Test your own code against mavform's simulator, as mavform's tests do.

* :func:`~mavform.testing.sitl.sitl`: ``mavform sitl`` as a process on free ports
  (a :class:`~mavform.testing.sitl.Sitl`: per vehicle its MAVSDK and pymavlink URLs);
* :func:`~mavform.testing.formation.formation`: broker + simulator + ground stations;
* :class:`~mavform.testing.broker.Broker`: an MQTT broker (mosquitto or amqtt);
* :mod:`~mavform.testing.procs`: processes, free ports, a GCS-link listener;
* :mod:`~mavform.testing.plugin`: the pytest fixtures ``mavform_sitl`` and
  ``mavform_formation`` (registered by the ``pytest11`` entry point). ``docs/testing.md``.
"""

from mavform.testing.broker import Broker
from mavform.testing.formation import Formation, formation
from mavform.testing.sitl import Sitl, Vehicle, sitl

__all__ = ["Broker", "Formation", "Sitl", "Vehicle", "formation", "sitl"]
