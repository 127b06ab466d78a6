"""How the step kernels are compiled (numba's ``njit``, cached on disk, IEEE arithmetic), and the
records their gains and state live in.

The kernels are the follower's step code written over float64 arrays and scalars; this is
the one place that says how they are compiled. No ``fastmath``: every operation is rounded
as Python would round it, in the order written (no reassociation, no fused multiply-add),
and ``math`` functions go to the same libm as CPython's, so a kernel returns the numbers
the same source gives when run by the interpreter (``NUMBA_DISABLE_JIT=1``).
``error_model="python"`` keeps Python's ZeroDivisionError on a float division by zero.

Gains and state reach the kernels as records: a numpy structured dtype names and types every
field; a kernel reads ``rec.field``. Records travel as structured arrays (``a[0]`` is the first):
typing one costs a call from Python ~0.2 us, a typing.NamedTuple ~2 us (measured).
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import sys
from pathlib import Path

import numpy as np

__all__ = ["kernel", "record", "records", "kernel_sources_key", "AOT_FOLDER", "MODULE", "export_name",
           "compiled_ahead"]


def kernel_sources_key(folder: Path) -> str:
    """A digest of the kernel modules in ``folder`` (those with an ``@kernel``), names and contents."""
    texts = [(p.name.encode(), p.read_bytes()) for p in sorted(folder.glob("*.py"))]
    return hashlib.sha256(b"\0".join(n + b"\0" + t for n, t in texts if b"@kernel" in t)).hexdigest()[:16]


# numba's cache checks the stamp of the file a kernel is in, not of the kernels it calls (the step kernels
# inline the equations of agents/tracking.py, funnels.py, ...): in a folder named for all the kernel sources
# together, editing one equation recompiles every kernel that uses it (an older version's folder is removed).
_SOURCES = kernel_sources_key(Path(__file__).parent)
_CACHE = Path(__file__).parent / "__pycache__" / f"kernels-{_SOURCES}"
# the kernels of protocol (protocol.wire_kernels: a follower's codecs, exported by agents.aot too), found without
# importing them
_PROTOCOL_KERNELS = Path(importlib.util.find_spec("protocol.wire_kernels").origin)
_AOT_KEY = hashlib.sha256(_SOURCES.encode() + (Path(__file__).parent / "aot.py").read_bytes()
                          + _PROTOCOL_KERNELS.read_bytes()).hexdigest()[:16]
AOT_FOLDER = Path(__file__).parent / "__pycache__" / f"aot-{_AOT_KEY}"
"""Where agents.aot builds the ahead-of-time module of the current kernel sources (and its own exports)."""


MODULE = "corral_kernels"
"""The ahead-of-time module's name."""


def export_name(module: str, name: str) -> str:
    """A kernel's name in the ahead-of-time module (module-qualified: two modules may share a kernel name)."""
    return f"{module.rsplit('.', 1)[-1]}__{name}"


def _ahead_of_time():
    """The ahead-of-time module (agents.aot) if ``CORRAL_AOT=1`` and it was built from the current sources."""
    if os.environ.get("CORRAL_AOT") != "1" or not AOT_FOLDER.is_dir():
        return None
    found = sorted(AOT_FOLDER.glob(f"{MODULE}*.so"))
    spec = importlib.util.spec_from_file_location(MODULE, found[0]) if found else None
    if spec is None:
        return None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_AOT = _ahead_of_time()
if _AOT is None:
    import numba

    if not os.environ.get("NUMBA_CACHE_DIR"):
        for _old in set(_CACHE.parent.glob("kernels-*")) - {_CACHE}:
            shutil.rmtree(_old, ignore_errors=True)
        numba.config.CACHE_DIR = str(_CACHE)


def compiled_ahead() -> bool:
    """Whether this process runs the ahead-of-time kernels (agents.aot) rather than numba's JIT."""
    return _AOT is not None


def kernel(fn=None, *, inline: bool = False):
    """``fn`` compiled to machine code on first call (and cached in __pycache__ for the next process).

    ``inline``: the kernel's body is compiled into every kernel that calls it (numba's ``inline="always"``):
    for the driver's steps, which the team engine's pass calls once per follower (a call's arguments, a
    few arrays of records, cost more than the little work each does). Under the ahead-of-time module, a
    kernel it exports is its compiled function; any other stays Python (the exported kernels have it
    compiled in; called from Python it runs on recarray records)."""
    if fn is None:
        return lambda f: kernel(f, inline=inline)
    if _AOT is not None:
        return getattr(_AOT, export_name(fn.__module__, fn.__name__), fn)
    options = dict(cache=True, nogil=True, error_model="python")
    helpers = getattr(sys.modules[fn.__module__], "compile_helpers", None)
    if helpers is not None:  # a module of plain kernels (protocol.wire_kernels): its helpers compiled first
        helpers(numba.njit(**options))
    return numba.njit(**options, inline="always" if inline else "never")(fn)


def records(dtype: np.dtype, n: int = 1) -> np.ndarray:
    """``n`` zeroed records of the structured ``dtype``, as kernels take them (``a[i].field``).

    The interpreter reads fields by attribute only on a recarray, which is what it gets when numba is
    disabled (compiled, a recarray costs ~4 us a call to type, a plain structured array ~0.2 us).
    """
    a = np.zeros(n, dtype=dtype)
    return a.view(np.recarray) if _AOT is not None or numba.config.DISABLE_JIT else a


def record(dtype: np.dtype, **values) -> np.ndarray:
    """One record of ``dtype`` (a one-element array: ``a[0]`` is the record), fields set from ``values``."""
    a = records(dtype)
    for name, value in values.items():
        a[name] = value
    return a
