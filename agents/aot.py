"""The follower's step kernels compiled ahead of time (numba.pycc) into one extension module, for follower processes
(with its codecs' kernels, protocol.wire_kernels: plain functions there, compiled here).

A follower process that JIT-loads its kernels holds numba, llvmlite and numba's target context: ~100 of its
~175 MiB peak RSS (docs/performance.md). The same kernels (agents.jit's, the same source and numba's same
code generation, no fastmath) compiled once into an extension module load as plain machine code: with
``CORRAL_AOT`` naming the module's folder, agents.jit hands out the module's functions and never imports
numba. Only the kernels a follower calls from Python are exported (the ones they call are compiled into
them); the signatures take arrays of any layout.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from agents.jit import AOT_FOLDER, MODULE, export_name

__all__ = ["EXPORTS", "build", "ensure"]

EXPORTS = (
    ("agents.follower", "sense_step"),
    ("agents.follower", "prepare_step"),
    ("agents.follower", "command_step"),
    ("agents.consensus", "exchange_step"),
    ("agents.consensus", "message_drift"),
    ("agents.lockstep", "lockstep_period"),
    ("agents.leader_filter", "mean_rows"),
    ("agents.leader_filter", "filter_start"),
    ("agents.leader_filter", "differentiated_average"),
    ("agents.leader_filter", "complementary_average"),
    ("protocol.wire_kernels", "read_sensors"),
    ("protocol.wire_kernels", "read_estimate"),
    ("protocol.wire_kernels", "encode_setpoint"),
)
"""(module, kernel) of every kernel a follower process calls from Python."""


def _signatures() -> dict:
    """Each export's numba signature: the types the follower passes, arrays of any layout."""
    import numba
    from numba import types as nt

    from agents.consensus import CONSENSUS, EDGE, ESTIMATOR
    from agents.follower import PHYSICAL, TICK
    from agents.leader_filter import COMPLEMENTARY, DIFFERENTIATOR

    f8 = nt.float64
    a1, a2 = nt.Array(f8, 1, "A"), nt.Array(f8, 2, "A")

    def recs(dtype):
        return nt.Array(numba.from_dtype(dtype), 1, "A")

    i8, u8 = nt.int64, nt.uint8
    ai8 = nt.Array(i8, 1, "A")
    buf = nt.Bytes(u8, 1, "C", readonly=True)  # a Zenoh payload's bytes
    v3 = nt.UniTuple(f8, 3)
    averages = nt.UniTuple(v3, 2)
    c2 = nt.Array(f8, 2, "C")
    tick, est, layer = recs(TICK), recs(ESTIMATOR), recs(PHYSICAL)
    td, cf, edges, cgains = recs(DIFFERENTIATOR), recs(COMPLEMENTARY), recs(EDGE), recs(CONSENSUS)
    frame = nt.Array(u8, 1, "C")
    return {
        "sense_step": i8(i8, f8, a1, a1, a2, tick, a2),
        "prepare_step": i8(i8, f8, a2, a2, tick, est, i8, td, cf, a1, a1, f8, f8),
        "command_step": nt.boolean(tick, est, layer, a2, a1),
        "exchange_step": nt.none(f8, est, a2, a2, a1, edges, cgains),
        "message_drift": nt.none(est, a1, a1, f8, f8),
        "lockstep_period": nt.UniTuple(i8, 4)(buf, i8, ai8, a1, c2, buf, nt.Array(i8, 2, "A"), f8, a2, a2, a1, tick,
                                              est, edges, cgains, layer, a2, a1, i8, td, cf, a1, a1, f8, f8, ai8, ai8,
                                              ai8, ai8, frame),
        "mean_rows": v3(a1),
        "filter_start": averages(a2, a2, a1, a1, nt.boolean),
        "differentiated_average": averages(a2, a2, a1, a1, recs(DIFFERENTIATOR)),
        "complementary_average": averages(a2, a2, a1, a1, recs(COMPLEMENTARY)),
        "read_sensors": nt.Tuple((i8,) * 6 + (f8, f8))(buf, i8, ai8, a1, c2),
        "read_estimate": nt.boolean(buf, i8, ai8, f8, a2, a2, a1, i8),
        "encode_setpoint": i8(a1, i8, i8, i8, i8, i8, ai8, frame),
    }


def build(out: Path) -> Path:
    """Compile :data:`EXPORTS` into ``out``/corral_kernels*.so (numba.pycc; a C compiler links it); returns ``out``.

    Run with the JIT kernels (not under ``CORRAL_AOT``): the exports are compiled from their source."""
    from numba.pycc import CC

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cc = CC(MODULE)
    cc.output_dir = str(out)
    cc.verbose = False
    sigs = _signatures()
    for module, name in EXPORTS:
        fn = getattr(importlib.import_module(module), name)
        cc.export(export_name(module, name), sigs[name])(getattr(fn, "py_func", fn))  # protocol's are plain functions
    cc.compile()
    return out


def ensure() -> bool:
    """The module of the current kernel sources built (agents.jit.AOT_FOLDER), unless it is already; False if it
    cannot be (no C compiler, say: followers then JIT-load their kernels). Built aside and renamed into place,
    so a launcher never sees half a module; the modules of older sources are removed."""
    import shutil
    import tempfile

    if any(AOT_FOLDER.glob(f"{MODULE}*.so")):
        return True
    AOT_FOLDER.parent.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(dir=AOT_FOLDER.parent, prefix="aot-building-") as tmp:
            build(Path(tmp) / "module")
            (Path(tmp) / "module").rename(AOT_FOLDER)
    except OSError:
        if not any(AOT_FOLDER.glob(f"{MODULE}*.so")):  # another launcher renamed its build into place first
            return False
    except Exception:  # noqa: BLE001 - numba.pycc or the compiler failed: the JIT kernels still run
        return False
    for old in AOT_FOLDER.parent.glob("aot-*"):
        if old != AOT_FOLDER and not old.name.startswith("aot-building-"):
            shutil.rmtree(old, ignore_errors=True)
    return True


if __name__ == "__main__":  # python -m agents.aot: build the module of the current sources, print its folder
    print(build(AOT_FOLDER))
