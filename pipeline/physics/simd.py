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
    the ring loads do not alias the lane state), ``prefer-vector-width=512``
    (LLVM's default for AVX-512 cores is 256 bits), and ``prefer-no-gather``:
    loads at per-lane indices become scalar loads and inserts instead of
    ``vgatherqpd``, which AMD Zen 4 runs as slow microcode (as Intel cores do
    since the Gather Data Sampling mitigation, why LLVM has this flag). Same
    values (a load is a load). While the tabulated law's lane loops read the
    table entry by entry, it made that kernel about 1.6x faster (20.6 -> 33.8
    M steps/s; README, Speed); they now read whole rows (``rows_to_lanes``),
    and the flag stays for any per-lane load LLVM would otherwise gather."""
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


@intrinsic
def rows_to_lanes(typingctx, tab, S, row_of, out, stride, l0):
    """Read 8 rows of 8 doubles of ``tab`` and write them transposed into the
    lane state: for lanes k = 0..7, the row ``r = int(S[row_of * stride + l0 +
    k])`` (tab[8 r .. 8 r + 7]) goes to S[(out + c) * stride + l0 + k], c =
    0..5 (its first 6 entries). Eight whole-row loads and an 8x8 transpose of
    shuffles (LLVM's generic vectors: unpacks and two-source permutes with
    AVX-512), where the lane loops would otherwise read the 48 entries one
    by one and insert each into a vector. The same values: loads and
    shuffles move bits.

    ``tab`` and ``S`` must be C-contiguous 1-D float64 arrays (anything else
    is refused at typing), and every row number in range: nothing is checked
    when it runs (the lane engine's rows come from intervals clamped to the
    table)."""
    from llvmlite import ir
    from numba import types

    if not all(isinstance(a, types.Array) and a.dtype == types.float64 and a.ndim == 1 and a.layout == "C"
               for a in (tab, S)):
        return None
    sig = types.none(tab, S, types.intp, types.intp, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        tab_v, s_v, row_of_v, out_v, stride_v, l0_v = args
        tab_a = context.make_array(signature.args[0])(context, builder, tab_v)
        s_a = context.make_array(signature.args[1])(context, builder, s_v)
        ix = row_of_v.type  # intp
        vec = ir.VectorType(ir.DoubleType(), 8)
        vptr = vec.as_pointer()
        base = builder.add(builder.mul(row_of_v, stride_v), l0_v)
        # the 8 row numbers as one vector (the lane loop stored them so: a load of the same width)
        r = builder.load(builder.bitcast(builder.gep(s_a.data, [base]), vptr), align=8)
        o = builder.shl(builder.fptosi(r, ir.VectorType(ix, 8)), ir.Constant(ir.VectorType(ix, 8), [3] * 8))
        rows = []
        for k in range(8):
            at = builder.extract_element(o, ir.Constant(ir.IntType(32), k))  # the row's first entry
            rows.append(builder.load(builder.bitcast(builder.gep(tab_a.data, [at]), vptr), align=8))

        def shuf(a, b, idx):
            return builder.shuffle_vector(a, b, ir.Constant(ir.VectorType(ir.IntType(32), 8), idx))
        lo, hi = [0, 8, 2, 10, 4, 12, 6, 14], [1, 9, 3, 11, 5, 13, 7, 15]
        t = []
        for k in range(0, 8, 2):  # t[2m], t[2m+1]: even and odd columns of rows 2m, 2m+1
            t += [shuf(rows[k], rows[k + 1], lo), shuf(rows[k], rows[k + 1], hi)]
        p_lo, p_hi = [0, 1, 8, 9, 4, 5, 12, 13], [2, 3, 10, 11, 6, 7, 14, 15]
        # u: columns (0, 4), (2, 6), (1, 5), (3, 7) of rows 0..3 and of rows 4..7
        u = []
        for g0 in (0, 4):
            tt = t[g0:g0 + 4]
            u.append([shuf(tt[0], tt[2], p_lo), shuf(tt[0], tt[2], p_hi), shuf(tt[1], tt[3], p_lo),
                      shuf(tt[1], tt[3], p_hi)])
        q_lo, q_hi = [0, 1, 2, 3, 8, 9, 10, 11], [4, 5, 6, 7, 12, 13, 14, 15]
        pair_of_column = {0: (0, q_lo), 4: (0, q_hi), 2: (1, q_lo), 6: (1, q_hi),
                          1: (2, q_lo), 5: (2, q_hi), 3: (3, q_lo), 7: (3, q_hi)}
        for c in range(6):
            m, q = pair_of_column[c]
            col = shuf(u[0][m], u[1][m], q)
            at = builder.add(builder.mul(builder.add(out_v, ir.Constant(out_v.type, c)), stride_v), l0_v)
            builder.store(col, builder.bitcast(builder.gep(s_a.data, [at]), vptr), align=8)
        return context.get_dummy_value()
    return sig, codegen
