"""Raw float64 pointers for the hot loops (no reference counting).

numba reference-counts every array variable: each time an inlined kernel binds an array
argument it emits an ``NRT_incref``/``NRT_decref`` pair, a call that spills every float
register and, for an array that owns memory, an atomic add. In the offline loop that was
about a third of a step. A ``float64*`` is a plain value, indexed like a 1-D array
(``ptr[i]``), so kernels written with nothing but indexing run on either; the hot loops
convert their arrays once at entry (:func:`f64_ptr_at`) and keep the arrays alive themselves.
Pointers carry no length and no bounds: only kernels that index with the named constants
(or a length passed alongside) take them.
"""

from __future__ import annotations

from numba import types

from bevhil._jit import intrinsic, njit


@intrinsic
def address_as_f64_ptr(typingctx, addr):
    """int64 address -> float64* (for ``numba.carray`` or direct indexing)."""
    sig = types.CPointer(types.float64)(types.int64)

    def codegen(context, builder, signature, args):
        ptr_t = context.get_value_type(types.CPointer(types.float64))
        return builder.inttoptr(args[0], ptr_t)

    return sig, codegen


@njit(inline="always")
def f64_ptr_at(a, offset):
    """Pointer to ``a[offset]`` of a C-contiguous float64 array (``offset`` in elements).
    The caller keeps ``a`` alive."""
    return address_as_f64_ptr(a.ctypes.data + 8 * offset)
