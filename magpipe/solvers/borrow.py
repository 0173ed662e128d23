"""Borrowed array views for the solvers' per-sample calls (no reference counting).

numba counts references to an array's buffer with an atomic add at the entry of a
compiled function that takes it, and a subtract at the exit, wherever its reference-count
pruning cannot prove them redundant (functions that call libm, say). The field model's
evaluation takes some fifteen arrays, so a filter paid about sixty atomic operations a
sample for them, a third of its time. ``borrow(a)`` is ``a`` without its memory-info
pointer: numba's reference counting skips such arrays (a null check).

Only for arrays whose owner outlives every use of the view: the function arguments of the
batch loop (its caller holds them) and views of them. Never return or store a borrowed
view, and never borrow a temporary.
"""

from __future__ import annotations

from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ..field.model import ModelArrays

__all__ = ["borrow", "borrow_model"]


@intrinsic
def borrow(typingctx, arr):
    """The array ``arr`` as a view that owns nothing (its meminfo and parent are null)."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        src = context.make_array(aryty)(context, builder, value=args[0])
        dst = context.make_array(aryty)(context, builder)
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        dst.nitems = src.nitems
        dst.itemsize = src.itemsize
        dst.data = src.data
        dst.shape = src.shape
        dst.strides = src.strides
        return dst._getvalue()

    return arr(arr), codegen


@njit(cache=True)
def borrow_model(m):
    """The ModelArrays tuple ``m`` with every array borrowed (its scalars as they are)."""
    return ModelArrays(
        borrow(m[0]),
        borrow(m[1]),
        borrow(m[2]),
        borrow(m[3]),
        borrow(m[4]),
        borrow(m[5]),
        m[6],
        m[7],
        borrow(m[8]),
        borrow(m[9]),
        m[10],
        borrow(m[11]),
        borrow(m[12]),
    )
