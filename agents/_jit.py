"""How the step kernels are compiled: numba's ``njit``, cached on disk, IEEE arithmetic.

The kernels are the follower's step code written over float64 arrays and scalars; this is
the one place that says how they are compiled. No ``fastmath``: every operation is rounded
as Python would round it, in the order written (no reassociation, no fused multiply-add),
and ``math`` functions go to the same libm as CPython's, so a kernel returns the numbers
the same source gives when run by the interpreter (``NUMBA_DISABLE_JIT=1``).
``error_model="python"`` keeps Python's ZeroDivisionError on a float division by zero.
"""

from __future__ import annotations

import numba

__all__ = ["kernel"]


def kernel(fn):
    """``fn`` compiled to machine code on first call (and cached in __pycache__ for the next process)."""
    return numba.njit(cache=True, nogil=True, error_model="python")(fn)
