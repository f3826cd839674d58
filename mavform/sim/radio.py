"""The MAVLink radio between a ground station and its vehicle, on the simulated clock.

One :class:`RadioLink` per vehicle holds two directions ("up" = ground to vehicle,
"down" = vehicle to ground), each one FIFO queue that a datagram passes in order:

1. **cut** (a fault): dropped, nothing sent;
2. **the radio's buffer**: a serial radio takes bytes over its UART at ``baud``
   (8N1: 10 bits a byte, so at most ``baud / 10`` bytes/s) and holds what it has
   not sent yet, up to ``buffer`` bytes; a datagram that does not fit is dropped
   (overflow). Its *queueing delay* is the time from being handed to the radio
   until its last byte has left: alone, its own ``10 n / baud``; behind a burst,
   the burst's bytes too. ``baud = 0`` ("udp", Wi-Fi): no limit, no delay;
3. **the air**: lost with probability ``loss`` (the radio's, and a ``link_loss``
   fault's, independent), else delivered ``latency`` (plus a ``link_delay``
   fault's delay) after its last byte left, give or take ``jitter`` (uniform in
   ``[-jitter, +jitter]``, never below 0) -- but never before the datagram ahead of
   it: a serial link does not reorder.

The profile's radio (:class:`RadioConfig`, ``[radio]`` in a profile) sets the
constant part; :class:`mavform.sim.faults.FaultInjector` writes its faults into
the same link's :attr:`RadioLink.loss`, :attr:`RadioLink.delay` and
:attr:`RadioLink.cut` (per direction) at their times, so a fault acts on the
radio's own queue. Random draws come from the link's own generators: per
direction, seeded from the run's seed and the vehicle's system id only
(:meth:`RadioLink.seeded`), so the draws do not depend on the fleet, the order
vehicles are built or the number of processes.

``clock_offset`` (s) is the ground station's clock minus the vehicle's boot clock:
the station's time stamps on the wire carry it (see
:attr:`mavform.station.groundstation.GroundStation.clock_offset`), and only MAVLink
TIMESYNC removes it.

Functional core: no clocks; times are passed in (simulated seconds).
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass

from sitl.disturbances import parse_baud

BITS_PER_BYTE = 10          # 8N1 on a UART: start bit, 8 data bits, stop bit
DEFAULT_BUFFER = 4096       # bytes the radio holds before it drops (a SiK radio: ~4 KiB)
EPS = 1e-9                  # s: a datagram due within this of a tick is that tick's


@dataclass(frozen=True)
class RadioConfig:
    """One direction's radio (both directions the same unless given apart).

    latency, jitter : s; loss : probability in [0, 1); baud : UART bits/s (0: no
    limit); buffer : bytes the radio holds; clock_offset : s (station - vehicle)."""

    latency: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    baud: int = 0
    buffer: int = DEFAULT_BUFFER
    clock_offset: float = 0.0

    def __post_init__(self) -> None:
        for name in ("latency", "jitter", "clock_offset"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"radio {name} must be a number >= 0 (s), got {v!r}")
        if not (isinstance(self.loss, (int, float)) and 0.0 <= self.loss < 1.0):
            raise ValueError(f"radio loss must be in [0, 1), got {self.loss!r}")
        object.__setattr__(self, "baud", parse_baud(self.baud, "radio baud"))
        if not (isinstance(self.buffer, (int, float)) and self.buffer >= 280):
            raise ValueError(f"radio buffer must be >= 280 bytes (one MAVLink 2 frame), "
                             f"got {self.buffer!r}")

    @property
    def perfect(self) -> bool:
        """Every datagram in the same tick, none lost (the link with no radio)."""
        return not (self.latency or self.jitter or self.loss or self.baud)

    @classmethod
    def from_dict(cls, d: dict | RadioConfig | None) -> RadioConfig | None:
        if d is None or isinstance(d, RadioConfig):
            return d
        return cls(**d)


def seeded_rng(seed: int, sysid: int, direction: str) -> random.Random:
    """The generator of one vehicle's link in one direction (seed and sysid only)."""
    return random.Random(f"mavform-radio:{int(seed)}:{int(sysid)}:{direction}")


def nbytes(item) -> int:
    """Bytes on the wire of a queued item: bytes, or a tuple holding them."""
    if isinstance(item, (bytes, bytearray, memoryview)):
        return len(item)
    if isinstance(item, tuple):
        return sum(len(x) for x in item if isinstance(x, (bytes, bytearray, memoryview)))
    return 0


class _Dir:
    """One direction's queue and counters."""

    __slots__ = ("q", "busy_until", "last_arrival", "sent", "delivered", "lost", "overflow",
                 "cut", "bytes", "bytes_delivered", "queued", "delay_sum", "delay_max",
                 "transmitted")

    def __init__(self) -> None:
        self.q: deque = deque()            # (arrival time, item), arrivals non-decreasing
        self.busy_until = -math.inf        # s: when the UART has sent every byte it holds
        self.last_arrival = -math.inf
        self.sent = self.delivered = self.lost = self.overflow = self.cut = 0
        self.bytes = self.bytes_delivered = self.queued = self.transmitted = 0
        self.delay_sum = self.delay_max = 0.0


class RadioLink:
    """A vehicle's MAVLink in both directions through one queue each (see the module
    docstring). Items are opaque (bytes, or tuples holding the bytes).

    ``radio``: a :class:`RadioConfig` for both directions, or ``{"up": cfg, "down":
    cfg}``; None = a perfect link that only faults impair. ``rng``: one generator for
    both directions, or ``{"up": rng, "down": rng}``.

    The fault hooks: :attr:`loss` (probability), :attr:`delay` (s) and :attr:`cut`
    (a count of cuts in force), per direction.
    """

    def __init__(self, rng=None, radio=None):
        if not isinstance(rng, dict):
            rng = rng or random.Random(0)
            rng = {"up": rng, "down": rng}
        self.rng = rng
        if not isinstance(radio, dict):
            radio = {"up": radio, "down": radio}
        self.radio = {d: RadioConfig.from_dict(radio.get(d)) or RadioConfig()
                      for d in ("up", "down")}
        self.loss = {"up": 0.0, "down": 0.0}
        self.delay = {"up": 0.0, "down": 0.0}
        self.cut = {"up": 0, "down": 0}
        self._d = {"up": _Dir(), "down": _Dir()}

    @classmethod
    def seeded(cls, radio, seed: int, sysid: int) -> RadioLink:
        """Vehicle ``sysid``'s link, its draws from ``seed`` and ``sysid`` alone."""
        return cls({d: seeded_rng(seed, sysid, d) for d in ("up", "down")}, radio)

    # -- what the fault injector and the co-simulation read ----------------------------
    @property
    def q(self) -> dict:
        return {d: s.q for d, s in self._d.items()}

    @property
    def dropped(self) -> dict:
        return {d: s.lost + s.overflow + s.cut for d, s in self._d.items()}

    @property
    def delayed(self) -> dict:
        return {d: s.queued for d, s in self._d.items()}

    @property
    def pending(self) -> bool:
        return bool(self._d["up"].q or self._d["down"].q)

    @property
    def active(self) -> bool:
        return any(self.loss.values()) or any(self.delay.values()) or any(self.cut.values()) \
            or not (self.radio["up"].perfect and self.radio["down"].perfect)

    def next_due(self) -> float:
        """The earliest arrival of a queued datagram (s; inf when none waits)."""
        a, b = self._d["up"].q, self._d["down"].q
        return min(a[0][0] if a else math.inf, b[0][0] if b else math.inf)

    # -- passing ------------------------------------------------------------------------
    def _pass(self, d: str, t: float, item) -> bool:
        s = self._d[d]
        s.sent += 1
        if self.cut[d]:
            s.cut += 1
            return False
        r = self.radio[d]
        n = nbytes(item)
        done = t
        if r.baud:
            per = BITS_PER_BYTE / r.baud          # s per byte
            start = s.busy_until if s.busy_until > t else t
            if (start - t) / per + n > r.buffer + EPS:
                s.overflow += 1                   # the radio's buffer is full
                return False
            done = s.busy_until = start + n * per
        s.transmitted += 1
        s.bytes += n
        qd = done - t
        s.delay_sum += qd
        if qd > s.delay_max:
            s.delay_max = qd
        rng = self.rng[d]
        pf, pr = self.loss[d], r.loss
        p = pf if not pr else pr if not pf else 1.0 - (1.0 - pr) * (1.0 - pf)
        if p > 0.0 and rng.random() < p:
            s.lost += 1                           # sent, lost in the air
            return False
        lat = r.latency + self.delay[d]
        if r.jitter:
            lat = max(lat + r.jitter * (2.0 * rng.random() - 1.0), 0.0)
        arrival = done + lat
        if arrival < s.last_arrival:
            arrival = s.last_arrival              # no overtaking on a serial link
        s.last_arrival = arrival
        if arrival <= t + EPS and not s.q:
            s.delivered += 1
            s.bytes_delivered += n
            return True
        s.q.append((arrival, item))
        s.queued += 1
        return False

    def up(self, t: float, item) -> bool:
        """True: deliver ``item`` now; False: dropped or queued (see :meth:`due_up`)."""
        return self._pass("up", t, item)

    def down(self, t: float, item) -> bool:
        return self._pass("down", t, item)

    def _due(self, d: str, t: float) -> list:
        s = self._d[d]
        q = s.q
        out = []
        while q and q[0][0] <= t + EPS:
            item = q.popleft()[1]
            out.append(item)
            s.bytes_delivered += nbytes(item)
        s.delivered += len(out)
        return out

    def due_up(self, t: float) -> list:
        return self._due("up", t)

    def due_down(self, t: float) -> list:
        return self._due("down", t)

    # -- counters -----------------------------------------------------------------------
    def stats(self, duration: float | None = None) -> dict:
        """Per direction: datagrams sent, delivered, dropped (lost in the air, buffer
        overflow, cut), bytes sent (over the radio) and delivered, the mean and
        maximum queueing delay (s), and with ``duration`` (s) the load in bytes/s."""
        out = {}
        for d, s in self._d.items():
            e = {"sent": s.sent, "delivered": s.delivered,
                 "dropped": s.lost + s.overflow + s.cut, "lost": s.lost,
                 "overflow": s.overflow, "cut": s.cut, "in_flight": len(s.q),
                 "bytes": s.bytes, "bytes_delivered": s.bytes_delivered,
                 "queue_delay_mean_s": s.delay_sum / s.transmitted if s.transmitted else 0.0,
                 "queue_delay_max_s": s.delay_max, "baud": self.radio[d].baud}
            if duration:
                e["load_Bps"] = s.bytes / duration
            out[d] = e
        return out
