"""LLVM hints for the lane kernels, as numba intrinsics (lowered into the
function that calls them): the lane loops need them to vectorize fully.
numba and llvmlite are imported when they are lowered (``jit``)."""
from __future__ import annotations

from .jit import intrinsic


@intrinsic
def vector_hints(typingctx):
    """Attributes of the function being compiled (an intrinsic is lowered into
    its caller): ``noalias`` on the data pointers of its array arguments (the
    callers pass distinct arrays; without it the vectorizer cannot prove that
    the gathers of the joint table or the ring loads do not alias the lane
    state) and ``prefer-vector-width=512`` (LLVM's default for AVX-512 cores
    is 256 bits)."""
    from llvmlite import ir
    from numba import types

    def codegen(context, builder, signature, args):
        fn = builder.function
        for a in fn.args:
            if isinstance(a.type, ir.PointerType) and a.name.startswith("arg.") and a.name.endswith(".4"):
                a.add_attribute("noalias")
        set.add(fn.attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()
    return types.none(), codegen


@intrinsic
def always_inline(typingctx):
    """Mark the function being compiled ``alwaysinline`` for LLVM. The lane
    helpers are compiled once each (a numba-level inline copies their IR at
    every call site and makes compilation very slow) and LLVM inlines them
    into the kernels, where the law code is a constant and the lane loops
    vectorize."""
    from numba import types

    def codegen(context, builder, signature, args):
        builder.function.attributes.add("alwaysinline")
        return context.get_dummy_value()
    return types.none(), codegen
