"""The fast co-simulation on several cores: vehicles and their ground stations sharded
over worker processes that run in lockstep, with the same flight bit for bit.

:class:`ParallelCoSim` is a drop-in for :class:`mavform.sim.cosim.CoSim`. It splits the
vehicles into ``workers`` contiguous shards; each shard is one process (this one
for shard 0, ``fork``-ed children for the others) that steps *its* vehicles, their
autopilots and their ground stations with the unchanged :meth:`CoSim.run` loop.
Every process keeps a full copy of the world: the other shards' vehicles are
*ghosts* whose true pose is refreshed at each barrier.

What couples vehicles, and how the shards stay exact
----------------------------------------------------
The shards meet at a barrier at the end of every contact tick (every 10 ms: the
world checks contacts every ``World._contact_every`` ticks) and exchange

* the true pose (and thrust) of their vehicles at each MOCAP capture instant since
  the last barrier: every process holds the same seeded
  :class:`~sitl.sensors.MocapSystem` and captures the frame from those poses
  *after* the barrier at the end of the capture tick (there is always one), which
  queues it for its release (capture + latency), so every shard publishes the very
  frames the single process would, with the same noise draws; the downwash between
  vehicles is computed there too, from the same poses, before the next tick, as
  the single process does at the capture;
* pose, velocity, ground and crash flags at the barrier tick, for the
  vehicle-vehicle contact check and the minimum separation. The check of tick T
  is made at the end of tick T instead of after the vehicles' step of tick T;
  that is only equivalent when no contact can happen at T, so at each barrier
  every shard bounds how far any two vehicles can close in before the next check
  (speeds now, plus :data:`A_MAX`); when a pair could touch, the next check is
  made at a mid-tick sync, exactly where the single process makes it. When no
  pair can touch within *two* contact ticks (vehicles apart, the usual case), the
  barrier of the contact tick between is skipped: each shard keeps its vehicles'
  poses of that tick, and the next barrier makes that tick's check first (its
  ground crashes, then its pairs), so the minimum separation and the crash list
  come out in the single process's order; a barrier is still made at once when
  vehicle states wait to be published;
* ground stations' :class:`~mavform.bus.VehicleState` messages (published every
  100 ms): held back and published into every shard's bus at the barrier of the
  same tick, in the global station order, so every station polls them at the same
  tick as in one process;
* each shard's "all my stations are done" flag, at the barrier inside
  :meth:`CoSim.done`, so that every shard stops at the same tick.

Bit-identical to the single process: given the same world, stations and seed,
the flight (every vehicle and estimator state, every MAVLink byte, the flight
logs, contacts and crashes) equals :class:`CoSim`'s, because each vehicle, its
autopilot and its station run exactly the same code on exactly the same inputs
in the same order, and the few cross-vehicle inputs are exchanged before they are
needed. Tests check it (``tests/test_parallel.py``). Not supported, and refused:
``hooks`` (fault injection reaches into every vehicle; use one process), and a
MOCAP latency below one tick.

After :meth:`ParallelCoSim.run`, the world object in this process holds the exact
state of shard 0's vehicles and, for the others, the final flags and true state
(armed, mode, landed, crashed, battery, pose) that :meth:`World.summary` reports;
:attr:`ParallelCoSim.stations` holds shard 0's ground stations and, for the
others, :class:`StationView` snapshots (phase, events, counters).

Costs: one barrier per 20 ms of simulated time while the vehicles are apart (per
10 ms, and mid-tick syncs, when two are close; a few kB of pickled floats posted
on a shared-memory :class:`_Board`, read by spinning then sleeping: no system call
on the fast path; pipes between every pair of processes as the fallback and for
commands, reports and errors; a few tens of microseconds on idle CPUs);
each process also generates every MOCAP frame (a few microseconds per body and
frame) and screens every pair of vehicles for contacts (numpy above
:data:`NUMPY_PAIRS` vehicles). The shards run in lockstep, so they only gain when
each worker has a CPU of its own: :func:`default_workers` counts idle CPUs. A
worker that shares its CPU with another busy process makes every shard wait at
each barrier, and the run can be slower than in one process.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import pickle
import struct
import time
import traceback
import weakref
from collections.abc import Callable

import numpy as np

from mavform.bus import InProcessBus
from mavform.sim.cosim import CoSim, Trace
from sitl.commander.vehicle import step_vehicles
from sitl.fw.sense import T_EPS
from sitl.fw.state import Fleet
from sitl.world import NUMPY_PAIRS, pair_candidates, tick_before

DONE_PHASES = ("done", "aborted")
#: Bound on any vehicle's acceleration (m/s^2) used to predict, at a barrier, whether
#: two vehicles can be in contact at the next check (the airframe reaches ~4 g).
A_MAX = 200.0
#: A barrier polls this long (s) before it blocks, when every worker has a CPU: the
#: other shard is usually a few microseconds away, and waking a blocked process costs more.
SPIN_S = 50e-6
#: Exchange through shared memory (x86) instead of pipes, and how long a barrier spins
#: on it before it sleeps in 20 us steps (when every worker has an idle CPU and fewer
#: than COARSE_PER_WORKER vehicles; else 0). Measured on the 2-vCPU VM: the demo
#: (1 vehicle per worker) 5.4-6.0 s without spinning, 4.4-5.1 s with 0.5 ms; 100
#: vehicles (50 per worker) 6.3 s per 2 simulated seconds without, 8.1 s with.
SHARED_MEMORY = True
SPIN_BOARD_S = 500e-6
_PROTO = pickle.HIGHEST_PROTOCOL

#: The commander's state outside the fleet arrays, reported back from the shards.
_VEHICLE_ATTRS = ("nav", "failsafe", "_bat_used_mah", "_bat_current", "home", "_took_off")
_STATION_ATTRS = ("phase", "phase_t", "t", "events", "desired", "setpoint", "failsafe",
                  "frames_seen", "vision_sent", "setpoints_sent", "last_latency", "armed", "mode",
                  "armable", "statustext", "own", "tel_pos", "tel_vel", "hb_t")


def vehicle_fingerprint(v, ap=None) -> tuple:
    """Everything that evolves in one simulated vehicle (every byte of its rows of the
    fleet arrays: airframe, IMU, sensor, estimator, shaper, controller, step record;
    the commander's state; MAVLink counters): equal fingerprints = the same flight."""
    f, i = v.fleet, v.row
    rows = b"".join(getattr(f, a)[i].tobytes() for a in Fleet.ARRAYS)
    fp = (rows, v.nav, v.failsafe, v._bat_used_mah, v.home)
    if ap is not None:
        fp = fp + (sorted(ap.tx.items()), sorted(ap.rx.items()), ap.bad_frames, ap.refusals)
    return tuple(repr(x) for x in fp)


def world_fingerprints(world) -> list[tuple]:
    """:func:`vehicle_fingerprint` of every vehicle of a world."""
    aps = world.autopilots or [None] * len(world.vehicles)
    return [vehicle_fingerprint(v, ap) for v, ap in zip(world.vehicles, aps)]


class WorkerError(RuntimeError):
    """A worker process of the parallel co-simulation failed (its traceback attached)."""


def fork_supported() -> bool:
    """True where worker processes can be forked (Linux, macOS)."""
    return "fork" in mp.get_all_start_methods()


def available_cpus() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def idle_cpus(sample_s: float = 0.1) -> float | None:
    """CPUs that other processes leave idle right now: from two reads of /proc/stat
    ``sample_s`` apart, counting this process's own threads as idle (numpy's BLAS
    threads spin for a while after a call); None if unknown (not Linux)."""
    def read():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[3] + (v[4] if len(v) > 4 else 0), sum(v[:8]), time.process_time()
    try:
        hz = os.sysconf("SC_CLK_TCK")
        i0, t0, c0 = read()
        time.sleep(sample_s)
        i1, t1, c1 = read()
    except (OSError, ValueError, IndexError):
        return None
    if t1 <= t0:
        return None
    ncpu = os.cpu_count() or 1
    busy = (t1 - t0) - (i1 - i0) - (c1 - c0) * hz     # ticks of the other processes
    return max(0.0, min(float(ncpu), ncpu * (1.0 - max(busy, 0.0) / (t1 - t0))))


#: Vehicles per worker from which a shard's work between two barriers (10 ms of
#: simulated time) is long enough to ride out a busy machine's scheduling.
COARSE_PER_WORKER = 5


def default_workers(n_vehicles: int, idle: float | None = ...) -> int:
    """Automatic worker count (the flight does not depend on it).

    The shards run in lockstep, one barrier per 10 ms of simulated time. With few
    vehicles per worker (< :data:`COARSE_PER_WORKER`) a shard computes only ~0.5 ms
    per vehicle between barriers, so every worker needs an idle CPU of its own: a
    worker that waits for its CPU makes all the others wait too, and the run is
    slower than in one process. With more vehicles per worker, the windows are long
    enough that one idle CPU plus a share of a busy one still pays. ``idle`` = idle
    CPUs now (default: sampled from /proc/stat for 50 ms; None = unknown)."""
    n = int(n_vehicles)
    if not fork_supported() or n < 2:
        return 1
    k = min(available_cpus(), n)
    if idle is ...:
        idle = idle_cpus()
    if idle is None or k < 2:
        return k
    need = k - 0.25 if n / k < COARSE_PER_WORKER else k - 1.0
    return k if idle >= need else 1


def shard_vehicles(n: int, workers: int) -> list[list[int]]:
    """Contiguous, balanced shards of vehicle indices ``0..n-1``."""
    workers = max(1, min(int(workers), n))
    base, extra = divmod(n, workers)
    out, i = [], 0
    for r in range(workers):
        k = base + (1 if r < extra else 0)
        out.append(list(range(i, i + k)))
        i += k
    return out


# ------------------------------------------------------------------------- exchange
class _Board:
    """Shared memory (an anonymous ``mmap`` inherited through ``fork``) where every rank
    posts its exchange item: per rank two buffers (alternate rounds), each a header
    ``(round, length)`` followed by the pickled item. A reader spins (then sleeps) on
    the header's round number: no system call, no cross-CPU wake-up on the fast path,
    which in a VM costs tens of microseconds per barrier. x86 only (its stores become
    visible in program order, so a reader that sees the round sees the data)."""

    HEAD = 16

    def __init__(self, size: int, slot: int):
        import mmap

        self.slot = int(slot)
        self.mm = mmap.mmap(-1, size * 2 * self.slot)

    @staticmethod
    def supported() -> bool:
        import platform

        return platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")

    def _off(self, rank: int, rnd: int) -> int:
        return (rank * 2 + (rnd & 1)) * self.slot

    def post(self, rank: int, rnd: int, blob: bytes) -> bool:
        """Post ``blob`` for round ``rnd``; False if it does not fit (use the pipes)."""
        off = self._off(rank, rnd)
        mm = self.mm
        n = len(blob)
        if n > self.slot - self.HEAD:
            _PACK_Q(mm, off + 8, -1)
        else:
            mm[off + self.HEAD:off + self.HEAD + n] = blob
            _PACK_Q(mm, off + 8, n)
        _PACK_Q(mm, off, rnd)                      # last: the round makes it visible
        return n <= self.slot - self.HEAD

    def ready(self, rank: int, rnd: int) -> bool:
        return _UNPACK_Q(self.mm, self._off(rank, rnd))[0] == rnd

    def take(self, rank: int, rnd: int) -> bytes | None:
        """The posted item (None: it went over the pipe)."""
        off = self._off(rank, rnd)
        n = _UNPACK_Q(self.mm, off + 8)[0]
        if n < 0:
            return None
        return self.mm[off + self.HEAD:off + self.HEAD + n]


def _pack_q(mm, off, v) -> None:
    struct.pack_into("<q", mm, off, v)


_PACK_Q = _pack_q
_UNPACK_Q = struct.Struct("<q").unpack_from


class _Comm:
    """All-gather between the shards: through a shared :class:`_Board` when there is one
    (spinning up to ``spin_s``, then sleeping in short steps), else over the pipe
    between every pair of processes. ``peers`` maps every other rank to its pipe; the
    pipes also carry rank 0's commands, the reports and a failing worker's traceback."""

    def __init__(self, rank: int, peers: dict, spin_s: float = 0.0, board: _Board | None = None):
        self.rank = rank
        self.peers = dict(sorted(peers.items()))
        self.size = len(self.peers) + 1
        self.spin_s = spin_s          # spin this long before sleeping (idle CPUs: less latency)
        self.board = board
        self.rounds = 0
        self.wait_s = 0.0             # time spent in all-gathers (waiting and copying)

    @property
    def conns(self) -> list:
        return list(self.peers.values())

    def _recv(self, conn):
        if self.spin_s > 0.0 and not conn.poll(0):
            t_end = time.perf_counter() + self.spin_s
            while time.perf_counter() < t_end and not conn.poll(0):
                pass
        try:
            item = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError) as exc:
            raise WorkerError(f"a worker of the parallel co-simulation died ({exc!r})") from None
        if isinstance(item, tuple) and item and item[0] == "__error__":
            raise WorkerError(f"a worker of the parallel co-simulation failed:\n{item[1]}")
        return item

    def send(self, conn, blob: bytes) -> None:
        """Send, or raise what a peer that has gone away said before it went."""
        try:
            conn.send_bytes(blob)
        except OSError:
            if conn.poll(0):
                self._recv(conn)
            raise WorkerError("a worker of the parallel co-simulation died") from None

    def _wait_board(self, r: int, rnd: int) -> None:
        board = self.board
        if board.ready(r, rnd):
            return
        pc = time.perf_counter
        t_spin = pc() + self.spin_s
        while pc() < t_spin:
            if board.ready(r, rnd):
                return
        conn = self.peers[r]
        k = 0
        while not board.ready(r, rnd):
            time.sleep(20e-6)
            k += 1
            if k % 200 == 0 and conn.poll(0):     # the peer said something: an error, or died
                self._recv(conn)
                raise WorkerError("a worker of the parallel co-simulation broke the protocol")

    def allgather(self, item) -> list:
        """Every rank's ``item``, indexed by rank."""
        t0 = time.perf_counter()
        self.rounds += 1
        rnd = self.rounds
        items = [None] * self.size
        items[self.rank] = item
        if self.peers:
            blob = pickle.dumps(item, _PROTO)
            board = self.board
            if board is not None:
                if not board.post(self.rank, rnd, blob):
                    for c in self.peers.values():
                        self.send(c, blob)
                for r in self.peers:
                    self._wait_board(r, rnd)
                    data = board.take(r, rnd)
                    items[r] = pickle.loads(data) if data is not None else \
                        self._recv(self.peers[r])
            else:
                for c in self.peers.values():
                    self.send(c, blob)
                for r, c in self.peers.items():
                    items[r] = self._recv(c)
        self.wait_s += time.perf_counter() - t0
        return items


# ---------------------------------------------------------------------------- world
class ShardWorld:
    """One shard's view of a :class:`sitl.world.World` (what :class:`CoSim` steps).

    Steps only the vehicles and autopilots of ``local``; the others are ghosts whose
    pose, velocity and ground/crash flags are refreshed at every barrier. MOCAP
    frames, contacts and the minimum separation are computed as
    :meth:`World.step` computes them (see the module docstring). ``t``, ``ticks``,
    ``crashes``, ``events`` and ``min_separation`` live in the wrapped world.
    """

    def __init__(self, world, local, comm: _Comm):
        self.w = world
        self.vehicles = world.vehicles
        self.autopilots = world.autopilots
        self.cfg = world.cfg
        self.dt = world.dt
        self.mocap = world.mocap
        if self.mocap.latency < self.dt - T_EPS:
            raise ValueError("the parallel co-simulation needs a MOCAP latency of at least one "
                             f"tick ({self.dt * 1e3:g} ms); got {self.mocap.latency * 1e3:g} ms")
        self.local = sorted(local)
        self._lset = set(self.local)
        self._lv = [world.vehicles[i] for i in self.local]
        self._rows = np.array([v.row for v in self._lv], dtype=np.int64)
        self._lap = [(i, world.autopilots[i]) for i in self.local] if world.autopilots else []
        self.comm = comm
        self.cosim = None                 # the shard's CoSim, for done flags and states
        self.frames: list = []
        self.outbox: list = []
        self._ce = int(getattr(world, "_contact_every", 10))
        self._tel = int(world.cfg.telemetry_every)
        self._caps: list[float] = []      # scheduled captures not yet made (times)
        self._snaps: list[list] = []      # local poses at each of those captures
        self._gcrash: list = []           # local ground crashes not yet shared: (t, i, why)
        self._eot = False                 # a barrier is owed at the end of this tick
        self._pairs_tick = -1             # contact tick whose pair check waits for the barrier
        self._mid_tick = -1               # contact tick that needs a mid-tick sync
        self._skip_tick = -1              # contact tick whose barrier is skipped (see _predict)
        self._late: list = []             # (tick, local poses) of skipped contact ticks
        self.skipped = 0
        self.global_done = False
        self.mid_syncs = 0
        self.late_contacts = 0            # contacts found at a barrier (should never happen)
        n = len(world.vehicles)
        self._iu = np.triu_indices(n, 1) if n > NUMPY_PAIRS else None
        self._gidx_by_name: dict[str, int] = {}

    # -- what CoSim reads and writes -------------------------------------------------
    @property
    def t(self) -> float:
        return self.w.t

    @property
    def ticks(self) -> int:
        return self.w.ticks

    def __getattr__(self, name):      # anything else: the wrapped world's
        return getattr(self.__dict__["w"], name)

    def deliver(self, index: int, link: str, data: bytes, sender=None) -> None:
        if index in self._lset and self.autopilots:
            self.autopilots[index].receive(self.w.t, link, data, sender)

    def take_outbox(self) -> list:
        out, self.outbox = self.outbox, []
        return out

    def take_frames(self) -> list:
        out, self.frames = self.frames, []
        return out

    # ------------------------------------------------------------------------ step
    def step(self, quiet: int = 0) -> None:
        """Advance this shard by 1 ms, after ``quiet`` quiet ticks (see
        :meth:`sitl.world.World.step`)."""
        if self._eot or self._deferred():
            self.barrier(None)
        w = self.w
        k = quiet + 1
        w.ticks += k
        tick = w.ticks
        t = w.t = tick * w.dt
        step_vehicles(self._lv, k, self._rows)
        m = self.mocap
        if m.schedule(t):
            # A capture: the barrier at the end of this tick exchanges the poses and
            # makes the frame, queued for its release as in one process. (The capture
            # tick is eventful anyway; a barrier just before the release would make
            # one more eventful tick, a vehicle step per vehicle, per frame.)
            self._caps.append(t)
            thrust = w.fleet.af["thrust"]
            self._snaps.append([(i, list(v.quad.pos), list(v.quad.q), float(thrust[i]))
                                for i, v in zip(self.local, self._lv)])
            self._eot = True
        frames = m.release(t)
        if frames:
            self.frames.extend(frames)
        if tick % self._ce == 0:
            self._ground(t)
            if self._mid_tick == tick:
                self._mid_sync(t)
                self._eot = True
            elif self._skip_tick == tick:
                # No pair can touch before the next barrier: this tick's pair check is
                # made there, from these poses (every shard skips the same ticks).
                self._late.append((tick, [(i, tuple(v.quad.pos), v.quad.on_ground, v.crashed)
                                          for i, v in zip(self.local, self._lv)]))
                self.skipped += 1
            else:
                self._pairs_tick = tick
                self._eot = True
        if self._lap and tick % self._tel == 0:
            out = self.outbox
            for i, ap in self._lap:
                if t >= ap.poll_due():
                    for link, data in ap.poll(t):
                        out.append((i, link, data))

    def quiet_ticks(self, limit: int) -> int:
        """As :meth:`sitl.world.World.quiet_ticks`, for this shard: a capture whose
        frame the next barrier makes counts with its release, as the queued frame
        does in one process."""
        t0 = self.w.ticks + 1
        stop = t0 + limit
        ce = self._ce
        stop = min(stop, -(-t0 // ce) * ce)
        m = self.mocap
        te = m.next_event()
        if self._caps:
            te = min(te, self._caps[0] + m.latency)
        stop = min(stop, tick_before(te, self.dt))
        if self._lap and stop > t0:
            tel = self._tel
            due = min(ap.poll_due() for _, ap in self._lap)
            stop = min(stop, -(-max(t0, tick_before(due, self.dt)) // tel) * tel)
        return max(0, stop - t0)

    def settle(self) -> None:
        """Make the barrier the last tick owes now (before a bus poll that
        :meth:`CoSim._poll_ahead` makes ahead of the next tick's vehicle step)."""
        if self._eot or self._deferred():
            self.barrier(None)

    def _deferred(self) -> bool:
        """Vehicle states wait for a barrier (one is owed even at a skipped contact tick:
        the stations poll them next tick)."""
        cs = self.cosim
        return cs is not None and bool(cs.bus.deferred)

    def _ground(self, t: float) -> None:
        """Hard ground impacts of the local vehicles (as World._contacts); recorded for
        the global crash list at the next exchange."""
        from sitl.world import HARD_IMPACT

        for i, v in zip(self.local, self._lv):
            q = v.quad
            if q.on_ground and q.impact_speed > HARD_IMPACT and not v.crashed:
                why = f"hard ground impact at {q.impact_speed:.1f} m/s"
                v.crash(why)
                self._gcrash.append((t, i, why))
            q.impact_speed = 0.0 if q.on_ground else q.impact_speed

    # ------------------------------------------------------------------ exchanges
    def _poses(self) -> list:
        q = self.w.fleet.af
        return [(i, q["pos"][i].tolist(), q["q"][i].tolist(), q["vel"][i].tolist(),
                 bool(q["on_ground"][i]), v.crashed) for i, v in zip(self.local, self._lv)]

    def _apply_poses(self, items) -> None:
        vs = self.vehicles
        lset = self._lset
        for it in items:
            for i, pos, q, vel, og, crashed in it["poses"]:
                if i in lset:
                    continue
                quad = vs[i].quad
                quad.pos, quad.q, quad.vel, quad.on_ground = pos, q, vel, og
                if crashed and not vs[i].crashed:
                    vs[i].crashed = True

    def _apply_ground_crashes(self, rows) -> None:
        """Record ground crashes ``(t, i, why)`` (sorted by time and vehicle) in the world."""
        from sitl.api import Severity

        w = self.w
        for t, i, why in rows:
            v = self.vehicles[i]
            if i not in self._lset:
                v.crash(why)
            w.crashes.append((t, v.sysid, why))
            w.events.append((t, v.sysid, int(Severity.EMERGENCY), f"Crash: {why}"))

    def _mid_sync(self, t: float) -> None:
        """Exchange poses after this tick's vehicle step and check contacts right here,
        where the single-process world checks them (a pair may touch now)."""
        self.mid_syncs += 1
        items = self.comm.allgather({"poses": self._poses(), "gcrash": self._gcrash})
        self._gcrash = []
        self._apply_poses(items)
        self._apply_ground_crashes(sorted((c for it in items for c in it["gcrash"]),
                                          key=lambda c: (c[0], c[1])))
        self._pairs(exact_only=False)

    def barrier(self, local_done: bool | None) -> bool:
        """The end-of-tick exchange (see the module docstring); returns the fleet's done
        flag (valid when every shard passed its own)."""
        self._eot = False
        cs = self.cosim
        states = []
        if cs is not None and cs.bus.deferred:
            states = [(self._gidx_by_name.get(s.name, 1 << 30), s) for s in cs.bus.deferred]
            cs.bus.deferred = []
        item = {"poses": self._poses(), "snaps": self._snaps, "gcrash": self._gcrash,
                "states": states, "done": local_done, "late": self._late}
        self._gcrash = []
        late = self._late
        self._late = []
        items = self.comm.allgather(item)
        # MOCAP captures, each from every vehicle's pose at its instant.
        if self._caps:
            vs = self.vehicles
            m = self.mocap
            for k, tc in enumerate(self._caps):
                saved = [(v.quad, v.quad.pos.copy(), v.quad.q.copy()) for v in self._lv]
                thrust = self.w.fleet.af["thrust"]
                for it in items:
                    for i, pos, q, th in it["snaps"][k]:
                        quad = vs[i].quad
                        quad.pos, quad.q = pos, q
                        thrust[i] = th
                m.capture_frame(tc)
                self.w.capture_coupling()           # the downwash, as in one process
                for quad, pos, q in saved:
                    quad.pos, quad.q = pos, q
            self._caps = []
            self._snaps = []
        gcrash = sorted((c for it in items for c in it["gcrash"]), key=lambda c: (c[0], c[1]))
        for k, (lt, _) in enumerate(late):
            # A skipped contact tick, in the single process's order: its ground
            # crashes, then its pair check on every vehicle's pose of that tick.
            t_lt = lt * self.dt + T_EPS
            self._apply_ground_crashes([c for c in gcrash if c[0] <= t_lt])
            gcrash = [c for c in gcrash if c[0] > t_lt]
            self._late_pairs([p for it in items for p in it["late"][k][1]])
        self._apply_poses(items)
        self._apply_ground_crashes(gcrash)
        tick = self.w.ticks
        if self._pairs_tick == tick:
            self._pairs(exact_only=True)
        self._pairs_tick = -1
        if tick % self._ce == 0:
            # No pair can touch within two contact ticks (the common case): the next
            # barrier is skipped. Else: may one touch at the next, in a mid-tick sync?
            self._predict(tick + 2 * self._ce, skip=True)
            if self._skip_tick != tick + self._ce:
                self._predict(tick + self._ce)
        if cs is not None:
            allstates = sorted((s for it in items for s in it["states"]), key=lambda s: s[0])
            for _, s in allstates:
                cs.bus.release_state(s)
        flags = [it["done"] for it in items]
        self.global_done = all(f is True for f in flags)
        return self.global_done

    def finish(self) -> None:
        """Settle a barrier still owed by the last tick, or the pair checks of skipped
        contact ticks (every shard calls it)."""
        if self._eot or self._late:
            self.barrier(None)

    # -------------------------------------------------------------------- contacts
    def _pairs(self, exact_only: bool) -> None:
        """The vehicle-vehicle part of World._contacts over all vehicles (ghosts current)."""
        w = self.w
        vs = self.vehicles
        n = len(vs)
        if n < 2:
            return
        lim = 2.0 * self.cfg.contact_radius
        if self._iu is None:
            pairs = ((i, j) for i in range(n) for j in range(i + 1, n))
        else:
            pairs = self._candidates(lim)
        contacts = w.check_pairs(pairs, lim)
        if exact_only:
            self.late_contacts += contacts    # the prediction failed: applied a tick late

    def _candidates(self, lim: float):
        """Pairs (in the single-process loop order) that may lower the minimum
        separation or touch: screened with numpy, decided exactly by the caller."""
        return pair_candidates(self.w.fleet.af, self._iu, self.w.min_separation, lim)

    def _late_pairs(self, poses) -> None:
        """The pair check of a skipped contact tick, from every vehicle's ``(i, pos,
        on_ground, crashed)`` of that tick (the current state is put back after)."""
        vs = self.vehicles
        saved = [(v, v.quad.pos.copy(), v.quad.on_ground, v.crashed) for v in vs]
        for i, pos, og, crashed in poses:
            v = vs[i]
            v.quad.pos, v.quad.on_ground, v.crashed = pos, og, crashed
        try:
            self._pairs(exact_only=True)
        finally:
            for v, pos, og, crashed in saved:
                crashed = crashed or v.crashed      # a (late) contact crash stays
                v.quad.pos, v.quad.on_ground, v.crashed = pos, og, crashed

    def _predict(self, next_tick: int, skip: bool = False) -> None:
        """Can any pair touch at the contact check of ``next_tick``? Then check there in
        a mid-tick sync. Every shard decides the same from the same exchanged data.

        With ``skip``: can any pair touch by ``next_tick`` (two contact ticks ahead)?
        If not, the barrier of the contact tick between is skipped: its pair check is
        made at the next barrier from the poses of that tick, in the same order."""
        vs = self.vehicles
        n = len(vs)
        if n < 2:
            return
        h = (next_tick - self.w.ticks) * self.dt
        lim = 2.0 * self.cfg.contact_radius + A_MAX * h * h + 1e-6
        if n <= NUMPY_PAIRS:
            sq = math.sqrt
            qs = [v.quad for v in vs]
            reach = [sq(q.vel[0] * q.vel[0] + q.vel[1] * q.vel[1] + q.vel[2] * q.vel[2]) * h
                     for q in qs]
            for i in range(n):
                pi = qs[i].pos
                for j in range(i + 1, n):
                    pj = qs[j].pos
                    dx, dy, dz = pi[0] - pj[0], pi[1] - pj[1], pi[2] - pj[2]
                    if sq(dx * dx + dy * dy + dz * dz) - reach[i] - reach[j] < lim:
                        if not skip:
                            self._mid_tick = next_tick
                        return
            if skip:
                self._skip_tick = self.w.ticks + self._ce
            return
        from scipy.spatial.distance import pdist

        P = np.array([v.quad.pos for v in vs], dtype=float)
        V = np.array([v.quad.vel for v in vs], dtype=float)
        s = np.sqrt((V * V).sum(axis=1)) * h
        if self._iu is None:
            iu, ju = np.triu_indices(n, 1)
        else:
            iu, ju = self._iu
        # Two vehicles can only close in by s_i + s_j: a quick bound first.
        d = pdist(P)
        if float(d.min()) - 2.0 * float(s.max()) >= lim or not bool(
                np.any(d - s[iu] - s[ju] < lim)):
            if skip:
                self._skip_tick = self.w.ticks + self._ce
            return
        if not skip:
            self._mid_tick = next_tick


# ----------------------------------------------------------------------- shard sim
class _ShardBus(InProcessBus):
    """In-process bus whose vehicle states wait for the barrier (global order)."""

    def __init__(self):
        super().__init__()
        self.deferred: list = []

    def publish_state(self, state) -> bool:
        self.deferred.append(state)
        return True

    def release_state(self, state) -> bool:
        return InProcessBus.publish_state(self, state)


class _ShardCoSim(CoSim):
    """:class:`CoSim` over one shard: its stations, a :class:`ShardWorld`, the barrier
    in :meth:`done`, and a trace of its own vehicles and stations."""

    def __init__(self, world: ShardWorld, stations, gidx, log_factory=None, **kw):
        super().__init__(world, stations, log_factory=log_factory, bus=_ShardBus(), **kw)
        self.gidx = list(gidx)
        self.samples: list = []

    def done(self) -> bool:
        return self.world.barrier(super().done())

    def _sample(self, t: float) -> None:
        self.samples.append((t, [list(v.quad.pos) for v in self.world._lv],
                             [gs.phase for gs in self.stations],
                             [list(gs.desired) if gs.desired is not None else [math.nan] * 3
                              for gs in self.stations]))

    def run_shard(self, duration, progress, stop_when_done) -> None:
        try:
            self.run(duration, progress=progress, stop_when_done=stop_when_done)
            self.world.finish()
        finally:
            for gs in self.stations:
                if gs.log is not None:
                    gs.log.flush()

    def report(self) -> dict:
        sw = self.world
        veh = {}
        for i, v in zip(sw.local, sw._lv):
            d = {a: getattr(v, a) for a in _VEHICLE_ATTRS if hasattr(v, a)}
            d["rows"] = {a: getattr(v.fleet, a)[v.row].copy() for a in Fleet.ARRAYS}
            veh[i] = d
        sta = {}
        for g, gs in zip(self.gidx, self.stations):
            sta[g] = {a: getattr(gs, a) for a in _STATION_ATTRS if hasattr(gs, a)}
        samples, self.samples = self.samples, []
        return {"vehicles": veh, "stations": sta, "samples": samples,
                "station_errors": dict(getattr(self, "station_errors", {})),
                "radio": self.radio_stats(),
                "dead": sorted(self.gidx[k] for k in getattr(self, "dead", ())),
                "rounds": sw.comm.rounds, "wait_s": sw.comm.wait_s, "mid_syncs": sw.mid_syncs,
                "skipped": sw.skipped, "late_contacts": sw.late_contacts, "t": sw.w.t, "ticks": sw.w.ticks,
                "cpu_s": time.process_time(),
                "fingerprints": {i: vehicle_fingerprint(v, sw.autopilots[i] if sw.autopilots
                                                        else None)
                                 for i, v in zip(sw.local, sw._lv)}}


class StationView:
    """What the parent process knows of a ground station run by a worker: its config and
    its state at the end of the last run (phase, events, counters, last setpoint)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.phase = "connect"
        self.log = None
        self.events: list = []
        self.desired = None
        self.setpoint = None
        self.failsafe = None
        self.own = None
        self.last_latency = math.nan
        self.armed = False
        self.mode = "?"

    def state_summary(self) -> dict:
        pos = self.own.pos if self.own is not None else (math.nan,) * 3
        yaw = self.own.yaw if self.own is not None else math.nan
        return {"name": self.cfg.name, "sysid": self.cfg.sysid, "role": self.cfg.role,
                "phase": self.phase, "mode": self.mode, "armed": self.armed, "pos": pos,
                "yaw": yaw, "failsafe": self.failsafe,
                "vision_sent": getattr(self, "vision_sent", 0),
                "setpoints_sent": getattr(self, "setpoints_sent", 0),
                "latency_ms": self.last_latency * 1e3}


def _worker_main(rank: int, peers: dict, close_fds, make, spin_s: float, board=None) -> None:
    """A forked worker: build its shard, then run / report / close on command (from rank 0)."""
    for c in close_fds:
        try:
            c.close()
        except OSError:
            pass
    conn = peers[0]
    try:
        comm = _Comm(rank, peers, spin_s, board)
        sim = make(rank, comm)
        while True:
            cmd = pickle.loads(conn.recv_bytes())
            if cmd[0] == "run":
                sim.run_shard(cmd[1], None, cmd[2])
                conn.send_bytes(pickle.dumps(("report", sim.report()), _PROTO))
            else:
                for gs in sim.stations:
                    if gs.log is not None:
                        gs.log.close()
                return
    except (EOFError, KeyboardInterrupt, WorkerError):
        return
    except BaseException:
        msg = pickle.dumps(("__error__", traceback.format_exc()), _PROTO)
        for c in peers.values():              # whoever waits for this worker hears why
            try:
                c.send_bytes(msg)
            except Exception:
                pass


def _shutdown(procs, conns) -> None:
    for c in conns:
        try:
            c.send_bytes(pickle.dumps(("close",), _PROTO))
        except Exception:
            pass
    for p in procs:
        p.join(timeout=5.0)
        if p.is_alive():
            p.terminate()
            p.join(timeout=2.0)
    for c in conns:
        try:
            c.close()
        except Exception:
            pass


class ParallelCoSim:
    """:class:`mavform.sim.cosim.CoSim` with the vehicles sharded over processes.

    Parameters
    ----------
    world : sitl.world.World
        Built with ``mavlink=True``, not stepped by anyone else from now on.
    stations : list of StationConfig
    log_factory : callable ``name -> log`` or None
        Called in the process that runs the station (shards > 0: a forked worker,
        which flushes its logs at the end of every :meth:`run` and closes them in
        :meth:`close`).
    workers : int or None
        Processes (this one included); None = :func:`default_workers`. Capped at
        the number of vehicles.
    **kw
        Passed on to each shard's :class:`CoSim` (e.g. ``commander_period``).
    """

    def __init__(self, world, stations, log_factory: Callable | None = None, bus=None,
                 workers: int | None = None, idle: float | None = ...,
                 **kw):
        if bus is not None:
            raise ValueError("the parallel co-simulation makes its own in-process buses "
                             "(bus= needs workers=1)")
        if not fork_supported():
            raise ValueError("the parallel co-simulation needs the 'fork' start method")
        cfgs = list(stations)
        index_of_sysid = {v.sysid: i for i, v in enumerate(world.vehicles)}
        for c in cfgs:
            if c.sysid not in index_of_sysid:
                raise ValueError(f"station {c.name}: no simulated vehicle with sysid {c.sysid}")
        if world.mocap.latency < world.dt - T_EPS:
            raise ValueError("the parallel co-simulation needs a MOCAP latency of at least one "
                             f"tick ({world.dt * 1e3:g} ms); got {world.mocap.latency * 1e3:g} ms")
        n = len(world.vehicles)
        if idle is ...:
            idle = idle_cpus()
        k = default_workers(n, idle) if workers is None else max(1, min(int(workers), n))
        self.world = world
        self.workers = k
        self.shards = shard_vehicles(n, k)
        self.index_of_sysid = index_of_sysid
        self.station_vehicle = [index_of_sysid[c.sysid] for c in cfgs]
        shard_of = {i: r for r, sh in enumerate(self.shards) for i in sh}
        self.station_shard = [shard_of[vi] for vi in self.station_vehicle]
        gidx_by_name = {c.name: g for g, c in enumerate(cfgs)}
        shards, station_shard = self.shards, self.station_shard

        def make(rank: int, comm: _Comm) -> _ShardCoSim:   # (no reference to self)
            sw = ShardWorld(world, shards[rank], comm)
            sw._gidx_by_name = gidx_by_name
            mine = [g for g, r in enumerate(station_shard) if r == rank]
            sim = _ShardCoSim(sw, [cfgs[g] for g in mine], mine, log_factory=log_factory, **kw)
            sw.cosim = sim
            return sim

        ctx = mp.get_context("fork")
        # Spin briefly at barriers only when every worker has an idle CPU (else it steals
        # the CPU the other shard needs) and the shards are small (short windows, where a
        # wake-up's latency counts; with long windows, spinning only slows the other vCPU).
        spin = SPIN_S if n / k < COARSE_PER_WORKER and (
            (idle is None and k <= available_cpus()) or (idle is not None and idle + 0.35 >= k)
        ) else 0.0
        board = _Board(k, max(1 << 16, 4096 * n)) if SHARED_MEMORY and _Board.supported() \
            else None
        spin_b = SPIN_BOARD_S if spin else 0.0
        ends: dict[int, dict[int, object]] = {r: {} for r in range(k)}   # rank -> peer -> conn
        for i in range(k):
            for j in range(i + 1, k):
                a, b = ctx.Pipe(duplex=True)
                ends[i][j], ends[j][i] = a, b
        every = [c for r in ends for c in ends[r].values()]
        self._procs = []
        self._conns = [ends[0][r] for r in range(1, k)]      # rank 0 -> worker r
        try:
            for r in range(1, k):
                mine = set(map(id, ends[r].values()))
                p = ctx.Process(target=_worker_main, name=f"mavform-shard-{r}",
                                args=(r, ends[r], [c for c in every if id(c) not in mine], make,
                                      spin_b if board is not None else spin, board), daemon=True)
                p.start()
                self._procs.append(p)
        except BaseException:
            _shutdown(self._procs, self._conns)
            raise
        finally:
            for r in range(1, k):
                for c in ends[r].values():
                    c.close()                 # the workers' ends live in the workers
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        try:
            self._local = make(0, _Comm(0, ends[0], spin_b if board is not None else spin,
                                        board))
        except BaseException:
            self.close()
            raise
        local = dict(zip(self._local.gidx, self._local.stations))
        self.stations = [local[g] if g in local else StationView(c) for g, c in enumerate(cfgs)]
        self.trace = Trace()
        self.wall_s = 0.0
        self.stats = {"workers": k, "rounds": 0, "wait_s": [0.0] * k, "cpu_s": [0.0] * k,
                      "mid_syncs": 0, "skipped": 0, "late_contacts": 0}
        self.station_errors: dict[str, str] = {}
        self.dead: set[int] = set()          # stations (global index) stopped for good
        self._fingerprints: dict[int, tuple] = {}
        self._radio: dict = {}

    # ------------------------------------------------------------------- running
    def run(self, duration: float, progress: Callable[[float], None] | None = None,
            stop_when_done: bool = True, hooks: Callable[[float], None] | None = None) -> None:
        """As :meth:`CoSim.run` (``hooks`` are refused: they need one process)."""
        if hooks is not None:
            raise ValueError("hooks (fault injection) need the single-process co-simulation "
                             "(workers=1)")
        if not self._finalizer.alive:
            raise RuntimeError("this parallel co-simulation is closed")
        wall0 = time.perf_counter()
        msg = pickle.dumps(("run", float(duration), bool(stop_when_done)), _PROTO)
        comm = self._local.world.comm
        try:
            for c in self._conns:
                comm.send(c, msg)
            self._local.run_shard(duration, progress, stop_when_done)
            reports = [self._local.report()]
            for c in self._conns:
                _, rep = comm._recv(c)
                reports.append(rep)
        except BaseException:
            self.close()
            raise
        self._merge(reports)
        self.wall_s += time.perf_counter() - wall0

    def done(self) -> bool:
        return all(gs.phase in DONE_PHASES for gs in self.stations)

    def radio_stats(self) -> dict:
        """As :meth:`CoSim.radio_stats`: every shard's radio links after the last run."""
        return dict(sorted(self._radio.items()))

    def fingerprints(self) -> list[tuple]:
        """:func:`vehicle_fingerprint` of every vehicle after the last run, each taken in
        the process that steps it (compare with :func:`world_fingerprints` of a
        single-process run)."""
        return [self._fingerprints[i] for i in range(len(self.world.vehicles))]

    def close(self) -> None:
        """Stop the worker processes (their logs are closed). Idempotent."""
        self._finalizer()

    def __enter__(self) -> ParallelCoSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------- merging
    def _merge(self, reports: list[dict]) -> None:
        w = self.world
        local = set(self.shards[0])
        for rep in reports[1:]:
            for i, d in rep["vehicles"].items():
                if i in local:
                    continue
                v = w.vehicles[i]
                for a, row in d.pop("rows").items():
                    getattr(v.fleet, a)[v.row] = row
                for a, val in d.items():
                    setattr(v, a, val)
            for g, d in rep["stations"].items():
                sv = self.stations[g]
                for a, val in d.items():
                    setattr(sv, a, val)
        st = self.stats
        st["rounds"] = reports[0]["rounds"]
        st["mid_syncs"] = reports[0]["mid_syncs"]
        st["skipped"] = reports[0]["skipped"]
        st["late_contacts"] = reports[0]["late_contacts"]
        for r, rep in enumerate(reports):
            self._fingerprints.update(rep["fingerprints"])
            st["wait_s"][r] = rep["wait_s"]
            st["cpu_s"][r] = rep["cpu_s"]           # process CPU time of that worker (s)
            self.station_errors.update(rep["station_errors"])
            self.dead.update(rep["dead"])
            self._radio.update(rep["radio"])
        # Trace: every shard sampled the same instants.
        n = len(w.vehicles)
        ns = len(self.stations)
        tr = self.trace
        for s in range(len(reports[0]["samples"])):
            pos = [None] * n
            phases = [None] * ns
            desired = [None] * ns
            t = reports[0]["samples"][s][0]
            for r, rep in enumerate(reports):
                _, p, ph, de = rep["samples"][s]
                for i, x in zip(self.shards[r], p):
                    pos[i] = x
                gl = [g for g, sh in enumerate(self.station_shard) if sh == r]
                for g, a, b in zip(gl, ph, de):
                    phases[g] = a
                    desired[g] = b
            tr.t.append(t)
            tr.pos.append(pos)
            tr.phases.append(phases)
            tr.desired.append(desired)


# ------------------------------------------------------------------------- entry points
def make_cosim(world, stations, log_factory: Callable | None = None, workers: int | None = None,
               **kw):
    """The fastest co-simulation for this world: a :class:`ParallelCoSim` when more than
    one worker is useful (and allowed), else the plain :class:`CoSim`.
    ``workers`` None = automatic (:func:`default_workers`). The flight is the same
    whatever is chosen."""
    n = len(world.vehicles)
    idle = idle_cpus() if n > 1 and (workers is None or workers > 1) else None
    k = default_workers(n, idle) if workers is None else max(1, min(int(workers), n))
    if k <= 1 or kw.get("bus") is not None or not fork_supported():
        return CoSim(world, stations, log_factory=log_factory, **kw)
    return ParallelCoSim(world, stations, log_factory=log_factory, workers=k,
                         idle=idle, **kw)
