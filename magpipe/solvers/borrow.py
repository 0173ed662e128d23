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

__all__ = ["borrow", "borrow_all", "borrow_model"]


def _borrowed(context, builder, aryty, value):
    src = context.make_array(aryty)(context, builder, value=value)
    dst = context.make_array(aryty)(context, builder)
    dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
    dst.parent = cgutils.get_null_value(dst.parent.type)
    dst.nitems = src.nitems
    dst.itemsize = src.itemsize
    dst.data = src.data
    dst.shape = src.shape
    dst.strides = src.strides
    return dst._getvalue()


@intrinsic
def borrow(typingctx, arr):
    """The array ``arr`` as a view that owns nothing (its meminfo and parent are null)."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, signature, args):
        return _borrowed(context, builder, signature.args[0], args[0])

    return arr(arr), codegen


@intrinsic
def borrow_all(typingctx, tup):
    """The (named) tuple ``tup`` with every array in it borrowed, other fields as they are:
    a work set whose fields pass to calls without reference counts (``w.h``, not ``w[1]``)."""
    if not isinstance(tup, types.BaseTuple):
        return None

    def codegen(context, builder, signature, args):
        tupty = signature.args[0]
        out = cgutils.get_null_value(context.get_value_type(tupty))
        for i, ty in enumerate(tupty.types):
            v = builder.extract_value(args[0], i)
            if isinstance(ty, types.Array):
                v = _borrowed(context, builder, ty, v)
            out = builder.insert_value(out, v, i)
        return out

    return tup(tup), codegen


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
