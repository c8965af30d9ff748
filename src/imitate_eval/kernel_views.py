"""Array views for the per-frame kernels that cost no reference counting.

Every array numba passes around inside compiled code carries its owner (a "meminfo"), and
every view made of it, every array handed to a function that is not inlined and every
branch that keeps one alive costs an atomic increment and decrement of that owner's count.
In the per-frame step (``FrameMapper.map_frame``) those atomics were about a quarter of the
arithmetic: the step takes some thirty views of its two context buffers and hands them to
the torso, limb and target kernels.

:func:`borrowed` gives a view of an argument without its owner: numba's increments and
decrements then test a null pointer and return. That is safe for exactly the use it is put
to here: a compiled function borrows its own arguments for the time of its call (the caller
holds them), and no view of them outlives the call (none is returned or stored). The
numbers computed are the same to the bit; only the bookkeeping is gone.

:func:`as_rows` reshapes a contiguous 1-D view into rows without numba's general reshape (a
call into its C helper for every view, about 30 ns each), for the fixed-size blocks of the
kernels' state buffers.
"""

from __future__ import annotations

from numba.core import cgutils, types
from numba.extending import intrinsic


@intrinsic
def borrowed(typingctx, array):
    """``array``'s view without its owner: the same data, shape and strides, no meminfo and
    no parent object (see the module's note for when that is safe)."""
    if not isinstance(array, types.Array):
        return None

    def codegen(context, builder, signature, args):
        source = context.make_array(array)(context, builder, value=args[0])
        view = context.make_array(array)(context, builder)
        view.meminfo = cgutils.get_null_value(view.meminfo.type)
        view.parent = cgutils.get_null_value(view.parent.type)
        view.nitems = source.nitems
        view.itemsize = source.itemsize
        view.data = source.data
        view.shape = source.shape
        view.strides = source.strides
        return view._getvalue()

    return array(array), codegen


@intrinsic
def as_rows(typingctx, flat, n_rows, n_cols):
    """The C-contiguous 1-D ``flat`` (exactly ``n_rows * n_cols`` long: the caller's slice
    says so) as an ``(n_rows, n_cols)`` C-contiguous view of the same data."""
    if not (isinstance(flat, types.Array) and flat.ndim == 1 and flat.layout == "C"
            and isinstance(n_rows, types.Integer) and isinstance(n_cols, types.Integer)):
        return None
    rows = types.Array(flat.dtype, 2, "C")

    def codegen(context, builder, signature, args):
        source = context.make_array(flat)(context, builder, value=args[0])
        view = context.make_array(rows)(context, builder)
        intp = context.get_value_type(types.intp)
        n_r = context.cast(builder, args[1], signature.args[1], types.intp)
        n_c = context.cast(builder, args[2], signature.args[2], types.intp)
        itemsize = context.get_constant(types.intp, context.get_abi_sizeof(
            context.get_data_type(flat.dtype)))
        shape = cgutils.pack_array(builder, [n_r, n_c], ty=intp)
        strides = cgutils.pack_array(builder, [builder.mul(n_c, itemsize), itemsize], ty=intp)
        context.populate_array(view, data=source.data, shape=shape, strides=strides,
                               itemsize=itemsize, meminfo=source.meminfo, parent=source.parent)
        # The view shares the source's owner: one more reference (a no-op on a borrowed one).
        context.nrt.incref(builder, flat, args[0])
        return view._getvalue()

    return rows(flat, n_rows, n_cols), codegen


__all__ = ["as_rows", "borrowed"]
