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
    is 256 bits), and ``prefer-no-gather``: the lanes' loads from the joint
    table become scalar loads and inserts instead of ``vgatherqpd``. That
    gives the same values (a load is a load) and made the tabulated law's
    kernel about 1.6x faster on AMD Zen 4 (20.6 -> 33.8 M steps/s;
    docs/speed.md), whose gathers are microcoded and slow, as they are on Intel cores
    since the Gather Data Sampling mitigation (why LLVM has this flag)."""
    import llvmlite.binding as llvm
    from llvmlite import ir
    from numba import types

    def codegen(context, builder, signature, args):
        fn = builder.function
        for a in fn.args:
            if isinstance(a.type, ir.PointerType) and a.name.startswith("arg.") and a.name.endswith(".4"):
                a.add_attribute("noalias")
        set.add(fn.attributes, '"prefer-vector-width"="512"')
        features = target_features(context.codegen(), llvm.llvm_version_info)
        if features is not None:
            set.add(fn.attributes, f'"target-features"="{features}"')
        return context.get_dummy_value()
    return types.none(), codegen


#: x86 architectures of LLVM target triples
_X86 = ("x86_64", "x86_64h", "i386", "i486", "i586", "i686")


def target_features(codegen, llvm_version: tuple) -> str | None:
    """The LLVM feature string of a kernel, or None to keep its target
    machine's: on x86 with an LLVM that knows the flag (LLVM 18 and later;
    older ones would warn at every compile and ignore it), the target
    machine's features and ``+prefer-no-gather``. A function's
    ``target-features`` replaces the target machine's, it does not add to
    them; numba keeps those as ``_tm_features`` (the host's for its JIT and
    for ``pipeline.compile``'s builds; empty means the CPU name's own). A
    numba without ``_tm_features`` gets None: the CPU name's features could
    include some the machine lacks (a virtual machine) or that
    ``NUMBA_CPU_FEATURES`` turned off."""
    triple = str(getattr(getattr(codegen, "_llvm_module", None), "triple", "") or "")
    if triple.split("-")[0] not in _X86 or tuple(llvm_version) < (18,) or not hasattr(codegen, "_tm_features"):
        return None
    features = str(codegen._tm_features or "")
    return ",".join(f for f in (features, "+prefer-no-gather") if f)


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
