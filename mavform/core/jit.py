"""The one place where numba compiles the simulator's step.

The firmware's stages (:mod:`mavform.core.rotations`, :mod:`mavform.flight.stages`, and the
modules a caller names, e.g. the simulator's ``sitl.fw``) are plain,
numba-compatible Python. :func:`load` replaces, in each of those modules, the functions it lists in ``JIT`` by their ``numba.njit``
versions (callers reach them as module attributes, so the compiled code calls
compiled code). With the environment variable ``MAVFORM_JIT=0`` nothing is
replaced: the very same functions run as Python, a debug mode whose results are
byte for byte those of the compiled step.

The compiled code is cached on disk (numba's cache), each module's in a directory
named after a digest of its source and its callees', so an edit recompiles what
may call it, and a cached load takes well under a second. :func:`load` is called
before any process forks, so shards inherit the compiled step.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import time
from pathlib import Path

import numpy as np

#: The flight code's modules whose ``JIT`` functions are compiled, callees first; a
#: package that builds on them names its own to :func:`load` (``sitl.fw.MODULES``).
CORE = ("mavform.core.rotations", "mavform.flight.stages")
#: numba options: Python's float semantics (no fastmath), numpy's division by zero.
OPTIONS = {"cache": True, "error_model": "numpy", "nogil": True}

_DONE: list = []
_STATE: dict = {}


def enabled() -> bool:
    """True when the step runs compiled (the default; False with ``MAVFORM_JIT=0``)."""
    return os.environ.get("MAVFORM_JIT", "1").strip() != "0"


def _cache_dir(mods) -> str:
    h = hashlib.sha256()
    for m in mods:
        h.update(Path(m.__file__).read_bytes())
    base = os.environ.get("MAVFORM_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"),
        "mavform")
    return os.path.join(base, "numba-" + h.hexdigest()[:16])


def load(*modules: str) -> dict:
    """Compile (or load from the cache) :data:`CORE` and ``modules`` (names, callees
    first) once per process, then call each new module's ``warm_up()`` (which calls
    every entry point once: compiled or loaded now, before any fork). Returns what
    happened: ``{"jit": bool, "load_s": seconds, "reason": why not}``."""
    want = list(CORE) + [m for m in modules if m not in CORE]
    todo = [m for m in want if m not in _DONE]
    if not todo:
        return _STATE
    mods = [importlib.import_module(name) for name in want]
    if not enabled():
        _DONE.extend(todo)
        _STATE.update(jit=False, load_s=0.0, reason="MAVFORM_JIT=0")
        return _STATE
    t0 = time.perf_counter()
    import numba

    for k, name in enumerate(want):
        if name not in todo:
            continue
        # Each module's cache directory: a digest of its source and its callees' (the
        # modules before it), so a module compiles once whichever process loads it
        # first, and an edit recompiles exactly what may call the edited code.
        numba.config.CACHE_DIR = _cache_dir(mods[:k + 1])
        m = mods[k]
        for fn in m.JIT:
            setattr(m, fn, numba.njit(**OPTIONS)(getattr(m, fn)))
        _DONE.append(name)
    _STATE.update(jit=True, reason="", numba=numba.__version__)
    for name in todo:
        warm = getattr(importlib.import_module(name), "warm_up", None)
        if warm is not None:
            warm()
    _STATE["load_s"] = _STATE.get("load_s", 0.0) + time.perf_counter() - t0
    return _STATE


_ENTRIES: dict = {}


def entry(fn):
    """The compiled entry point of ``fn`` for the types it was first compiled for (the
    warm-up's): a call without numba's type dispatch (~1 us instead of ~20 us for the
    step's record arrays). The function itself when the stages run as Python. Only for
    calls with exactly those types (the fleet's arrays, int64 rows, Python numbers)."""
    if not _STATE.get("jit"):
        return fn
    ep = _ENTRIES.get(fn)
    if ep is None:
        sigs = fn.signatures
        ep = _ENTRIES[fn] = fn.overloads[sigs[0]].entry_point if len(sigs) == 1 else fn
    return ep


def call(fn, *args):
    """``fn(*args)`` through its :func:`entry` point (the calls of the Python views)."""
    return entry(fn)(*args)


def loaded() -> bool:
    """True once :func:`load` has run in this process (compiled or not)."""
    return bool(_STATE)


def compiled() -> bool:
    """True once :func:`load` has compiled the stages in this process."""
    return bool(_STATE.get("jit"))


def arg(a):
    """How a record array is handed to a stage: as it is when compiled, as a
    ``numpy.recarray`` view (attribute access to fields) when the stages run as Python
    (``MAVFORM_JIT=0``, or before :func:`load`)."""
    return a if _STATE.get("jit") else a.view(np.recarray)


class Row:
    """A Python object that is a view over one row of a record array (its state lives
    there, where the compiled step reads and writes it). Without an array it owns a
    one-row array. Subclasses declare fields with :func:`field`."""

    DTYPE: np.dtype = None
    #: The compiled modules (besides :data:`CORE`) this row's code is in.
    MODULES: tuple = ()

    def _bind(self, array=None, row: int = 0) -> None:
        load(*self.MODULES)
        if array is None:
            array = np.zeros(1, self.DTYPE)
        self._a = array
        self._i = int(row)
        #: What the stages get: the array, or its recarray view when they run as Python
        #: (decided by :func:`load` above, for the life of the process).
        self._arg = arg(array)

    def _span(self, first: str, n: int) -> np.ndarray:
        """A view of ``n`` consecutive elements of this row starting at field ``first``
        (fields of one type laid out back to back), for reading several at once."""
        a = self._a
        ftype, off = a.dtype.fields[first][:2]
        base = ftype.base if ftype.subdtype else ftype
        return np.ndarray((n,), base, buffer=a, offset=off + self._i * a.dtype.itemsize)

    @property
    def record(self):
        """This object's row (a ``numpy.void`` view)."""
        return self._a[self._i]


def cell(array, name: str, row: int) -> memoryview:
    """A memoryview of scalar field ``name`` of ``array[row]``: ``cell[0]`` reads and
    writes it in ~75 ns (a ``numpy.void`` field access takes ~500 ns), for the fields
    the commander reads many times a cycle."""
    return memoryview(array[name][row:row + 1])


def vector(name: str, doc: str) -> property:
    """A read-only property: sub-array field ``name`` of the row as a tuple of floats."""
    def get(self):
        return tuple(self._a[name][self._i].tolist())

    return property(get, doc=doc)


def field(name: str, kind=float, doc: str = ""):
    """A property over field ``name`` of the row: a scalar as ``kind`` (float, int or
    bool), a sub-array as a writable numpy view; assignment writes the row."""

    def get(self):
        v = self._a[name][self._i]
        return kind(v) if v.ndim == 0 else v

    def set(self, value):
        self._a[name][self._i] = value

    return property(get, set, doc=doc or f"``{name}`` of this row")
