"""The tabulated law's window step of one block of 8 lanes, as vector code.

``lanes`` steps a block of 8 lanes whose deflections left their kept
intervals on a *window* of three consecutive table intervals per lane and
joint (module docstring of ``lanes``). This module gives that step as a
numba intrinsic, ``window_step``, written as LLVM vector IR. numba's lane
loops are vectorized by LLVM's loop vectorizer, which turns a lookup by a
lane-varying index into scalar loads and inserts (or a gather), never into a
register permute; and the window's 34 values per lane, read before the step
and held through its four stages, spill.

``window_step`` first finds each lane's window: its first interval ``i``
is the kept interval ``lo`` where the deflection's rate at the start of the
step is >= 0, else ``lo - 2`` (so the window holds ``lo`` and the next two
intervals in the direction the deflection moves), clamped to the table's
-1..n-2 (shifted inwards at its ends). Then, for each joint, with ``m`` the
lowest first row of the 8 lanes:

- when every lane's three rows lie among the 16 table rows from ``m``
  (both joints; on bench_kernel's slice 66 % of the window steps from the
  step start), or among the 32 from ``m`` (22 % more), it does the whole RK4
  step as vectors and returns True. At every evaluation each lane's
  interval is chosen among its window's three by two comparisons with the
  window's inner bounds, as ``kernel_laws.lane_force``'s PPOLY chooses it,
  and the interval's coefficients and origin are looked up in registers:
  per value one ``vpermt2pd`` of the 16 rows (two loads), or two and a
  select of the 32;
- otherwise (and on a machine without AVX-512) it writes each lane's window
  to rows of the lane state (``window_rows``: 4 bounds and 12 coefficients
  per joint) and returns False; the kernel then steps the block with its
  lane loops, which read those rows.

Bit-identity: every value looked up is the table's own, and the step
evaluates the scalar engine's expressions in their order (``lanes._advance``,
``_step``, ``_accel``, ``_cut_force``, ``kernel_laws.lane_force``'s PPOLY):
IEEE add, sub, mul and div are correctly rounded in vector form as in scalar
form, nothing is contracted into an FMA (no fast-math flags), and a select
gives what the scalar branch gives. tests/physics/test_lanes.py and
``benchmarks/check_lanes_identity.py`` compare the engines bit for bit.
"""
from __future__ import annotations

from .jit import intrinsic

#: a table of up to this many rows (the law's intervals and its two
#: extensions) is looked up from registers when ``window_rows`` writes a
#: window: 4 two-source permutes of 16 doubles each and 3 selects per value
PERMUTE_ROWS = 64
#: rows of zeros after each column of ``columns``: the 32 rows read from any
#: window's first row lie inside the column
PAD = 32
#: the columns of ``columns``: lane_table's row entries 0..6
COLUMNS = ("lb", "ub", "a", "b", "c", "e", "origin")


def columns(tab):
    """The rows of 8 of ``kernel_laws.lane_table`` by column, as ``window_step``
    reads them: ``COLUMNS`` x P, P = max(``PERMUTE_ROWS``, rows) + ``PAD``
    (zeros after the last row: read, never chosen)."""
    import numpy as np

    rows = np.asarray(tab, dtype=float).reshape(-1, 8)
    cols = np.zeros((len(COLUMNS), max(PERMUTE_ROWS, rows.shape[0]) + PAD))
    cols[:, :rows.shape[0]] = rows[:, :len(COLUMNS)].T
    return cols


def has_avx512(codegen) -> bool:
    """Whether the machine code of ``codegen`` may use AVX-512F instructions
    (numba's target machine features: the host's, or ``NUMBA_CPU_FEATURES``;
    False when unknown)."""
    features = str(getattr(codegen, "_tm_features", "") or "")
    return "+avx512f" in features.split(",")


def _arrays_ok(types, st, arrays):
    return (isinstance(st, types.UniTuple) and st.count == 12 and st.dtype == types.float64
            and all(isinstance(a, types.Array) and a.dtype == types.float64 and a.ndim == nd and a.layout == "C"
                    for a, nd in arrays))


@intrinsic
def window_step(typingctx, st, cols, S, R, h0, dt, last, slots, stride, l0):
    """The tabulated law's window step of lanes l0..l0+7 (module docstring).
    True: it stepped them and wrote to their rows of ``S`` what the kernel
    writes after ``lanes._advance`` (``_keep``'s _N1.._N4, _RDB, _RDC and
    ``_store_j``'s intervals, bounds, coefficients and _OK). False: it wrote
    their windows to the rows _WF, _WIN.. of ``S`` (``window_rows``) for the
    kernel's lane loops.

    ``st`` the structure tuple (12 floats), ``cols`` the table by columns
    (``columns``), ``S`` the lane state (rows of ``stride`` doubles), ``R``
    the surface ring, ``slots`` the ring offsets s0..s4 of the step's
    stencil, ``last`` = n - 2 (the last first interval of a window, as a
    double). ``cols``, ``S`` and ``R`` must be C-contiguous float64 arrays
    (refused at typing otherwise); nothing is checked when it runs (the
    lane engine's intervals lie in the table)."""
    from numba import types

    if not _arrays_ok(types, st, ((cols, 2), (S, 1), (R, 1))):
        return None
    sig = types.boolean(st, cols, S, R, types.float64, types.float64, types.float64,
                        types.UniTuple(types.intp, 5), types.intp, types.intp)

    def codegen(context, builder, signature, args):
        st_v, cols_v, s_v, r_v, h0_v, dt_v, last_v, slots_v, stride_v, l0_v = args
        g = _Gen(context, builder, signature.args, st_v, cols_v, s_v, last_v, stride_v, l0_v)
        return g.step(context.make_array(signature.args[3])(context, builder, r_v), h0_v, dt_v, slots_v)
    return sig, codegen


@intrinsic
def window_rows(typingctx, st, cols, S, last, stride, l0):
    """The windows of lanes l0..l0+7 to their rows of ``S``: the rows _WF + j
    (the first interval of joint j's window) and _WIN + 16 j + k, k = 0..15
    (its bounds lb[i], lb[i+1], lb[i+2], ub[i+2] and the coefficients
    a, b, c, e of the intervals i, i+1, i+2), what ``window_step`` writes
    when it returns False. Arguments as ``window_step``'s."""
    from numba import types

    if not _arrays_ok(types, st, ((cols, 2), (S, 1))):
        return None
    sig = types.none(st, cols, S, types.float64, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        st_v, cols_v, s_v, last_v, stride_v, l0_v = args
        _Gen(context, builder, signature.args, st_v, cols_v, s_v, last_v, stride_v, l0_v).rows()
        return context.get_dummy_value()
    return sig, codegen


class _Gen:
    """The IR of ``window_step`` and ``window_rows`` for one call site: 8-double
    vectors, each operation an IEEE instruction without fast-math flags."""

    def __init__(self, context, builder, argtypes, st_v, cols_v, s_v, last_v, stride_v, l0_v):
        from llvmlite import ir

        from . import lanes  # the lane state's rows (lanes imports this module)
        self.ir, self.b, self.ln, self.context = ir, builder, lanes, context
        self.vec = ir.VectorType(ir.DoubleType(), 8)
        self.ix = ir.IntType(64)
        self.ivec = ir.VectorType(self.ix, 8)
        self.i32 = ir.IntType(32)
        self.cols = context.make_array(argtypes[1])(context, builder, cols_v)
        self.s_a = context.make_array(argtypes[2])(context, builder, s_v)
        self.P = builder.extract_value(self.cols.shape, 1)
        self.stride, self.l0 = stride_v, l0_v
        self.avx512 = has_avx512(context.codegen())
        self.st = [self.splat(builder.extract_value(st_v, i)) for i in range(12)]
        # the columns' address through an empty asm: LLVM can neither hoist their loads out of the
        # kernel's step loop (the registers held through it would spill) nor share them between steps
        self.data = builder.asm(ir.FunctionType(self.cols.data.type, [self.cols.data.type]), "", "=r,0",
                                [self.cols.data], side_effect=True)
        self._windows(last_v)

    # -- vectors ------------------------------------------------------------
    def k(self, v):
        return self.ir.Constant(self.ix, v)

    def splat(self, x):
        ir, b = self.ir, self.b
        t = self.ivec if x.type == self.ix else self.vec
        v = b.insert_element(ir.Constant(t, ir.Undefined), x, ir.Constant(self.i32, 0))
        return b.shuffle_vector(v, ir.Constant(t, ir.Undefined), ir.Constant(ir.VectorType(self.i32, 8), [0] * 8))

    def const(self, v):
        return self.ir.Constant(self.vec, [float(v)] * 8)

    def iconst(self, v):
        return self.ir.Constant(self.ivec, [int(v)] * 8)

    def add(self, x, y):
        return self.b.fadd(x, y)

    def sub(self, x, y):
        return self.b.fsub(x, y)

    def mul(self, x, y):
        return self.b.fmul(x, y)

    def cmp(self, op, x, y):  # Python's <, <=, >, >= on floats: ordered comparisons
        return self.b.fcmp_ordered(op, x, y)

    def sel(self, m, x, y):
        return self.b.select(m, x, y)

    # -- memory -------------------------------------------------------------
    def row_ptr(self, row):  # lanes l0..l0+7 of the lane state's row
        b = self.b
        at = b.add(b.mul(self.k(row), self.stride), self.l0)
        return b.bitcast(b.gep(self.s_a.data, [at]), self.vec.as_pointer())

    def load_row(self, row):
        return self.b.load(self.row_ptr(row), align=8)

    def store_row(self, row, v):
        self.b.store(v, self.row_ptr(row), align=8)

    def vload(self, at):  # 8 consecutive doubles of the columns from index at
        b = self.b
        return b.load(b.bitcast(b.gep(self.data, [at]), self.vec.as_pointer()), align=8)

    def column_at(self, c, at):
        return self.b.add(self.b.mul(self.k(c), self.P), at)

    def permute(self, lo, idx, hi):  # lo/hi[idx & 15], 16 doubles in two registers
        ir = self.ir
        fn = self.b.module.declare_intrinsic("llvm.x86.avx512.vpermi2var.pd.512",
                                             fnty=ir.FunctionType(self.vec, [self.vec, self.ivec, self.vec]))
        return self.b.call(fn, [lo, idx, hi])

    def bit(self, iv, v):
        return self.b.icmp_signed("!=", self.b.and_(iv, self.iconst(v)), self.iconst(0))

    # -- the windows --------------------------------------------------------
    def _windows(self, last_v):
        """Each lane's first interval per joint (as a double) and its rows i + 1 + r, r = 0..2."""
        b, ln = self.b, self.ln
        v1 = self.load_row(ln._V1)
        v2 = self.load_row(ln._V2)
        last = self.splat(last_v)
        self.first, self.idx = [], []
        for j, lo_row in enumerate((ln._LO1, ln._LO2)):
            rate = self.add(self.mul(self.st[4 + 2 * j], v1), self.mul(self.st[5 + 2 * j], v2))
            lo = self.load_row(lo_row)
            f = self.sel(self.cmp(">=", rate, self.const(0.0)), lo, self.sub(lo, self.const(2.0)))
            f = self.sel(self.cmp("<", f, self.const(-1.0)), self.const(-1.0), f)
            f = self.sel(self.cmp(">", f, last), last, f)
            self.first.append(f)
            row = b.add(b.fptosi(f, self.ivec), self.iconst(1))
            self.idx.append([b.add(row, self.iconst(r)) for r in range(3)])

    def _reduce(self, op, iv):
        ir = self.ir
        fn = self.b.module.declare_intrinsic(f"llvm.vector.reduce.{op}.v8i64",
                                             fnty=ir.FunctionType(self.ix, [self.ivec]))
        return self.b.call(fn, [iv])

    def _spreads(self):
        """Per joint: m, the lowest first row of the 8 lanes, and how far
        above it the highest lies (each lane's rows are its first and the
        next two, so they lie among the ``w`` from m when the spread is at
        most w - 3)."""
        m = [self._reduce("smin", self.idx[j][0]) for j in range(2)]
        return m, [self.b.sub(self._reduce("smax", self.idx[j][0]), m[j]) for j in range(2)]

    def _from_m(self, c, j, rel, m, width, parts=None):
        """Column c at the rows m[j] + rel among the ``width`` (16 or 32) from
        m[j]: one permute of two loads, or two and a select of four. ``parts``:
        a dict that keeps each column's loads for the next lookups (where
        stores in between would make LLVM load them again)."""
        b = self.b
        z = parts.get((c, j)) if parts is not None else None
        if z is None:
            at = self.column_at(c, m[j])
            z = [self.vload(b.add(at, self.k(8 * q))) for q in range(width // 8)]
            if parts is not None:
                parts[c, j] = z
        p = [self.permute(z[2 * h], rel, z[2 * h + 1]) for h in range(width // 16)]
        return p[0] if width == 16 else b.select(self.bit(rel, 16), p[1], p[0])

    def _rel(self, j, m):
        """Each lane's rows i + 1 + r, r = 0..2, counted from m[j]."""
        return [self.b.sub(self.idx[j][r], self.splat(m[j])) for r in range(3)]

    def rows(self, near=None, m=None):
        """``window_rows``: joint by joint, column by column (a column's
        registers are dead after its lookups). With AVX-512: the 16 rows
        from m where they hold the window (``near``, computed here when not
        given), else 4 permutes of the table's 64 rows where it has no more,
        else loads and inserts; without AVX-512 loads and inserts."""
        ir, b, ln = self.ir, self.b, self.ln
        # (column, r) of the 16 values of a joint's window, in their order: 4 bounds, (a, b, c, e) x 3
        wanted = [(0, 0), (0, 1), (0, 2), (1, 2)] + [(c, r) for r in range(3) for c in (2, 3, 4, 5)]

        def store_joint(j, look):
            self.store_row(ln._WF + j, self.first[j])
            for c in range(6):
                for n, (cn, r) in enumerate(wanted):
                    if cn == c:
                        self.store_row(ln._WIN + 16 * j + n, look(c, r))

        def by_loads(j):
            def look(c, r):
                v = ir.Constant(self.vec, ir.Undefined)
                for q in range(8):
                    at = self.column_at(c, b.extract_element(self.idx[j][r], ir.Constant(self.i32, q)))
                    v = b.insert_element(v, b.load(b.gep(self.cols.data, [at]), align=8), ir.Constant(self.i32, q))
                return v
            store_joint(j, look)

        if not self.avx512:
            for j in range(2):
                by_loads(j)
            return
        if m is None:
            m, spread = self._spreads()
            near = [b.icmp_signed("<=", spread[j], self.k(16 - 3)) for j in range(2)]

        def near_rows(j):
            rel = self._rel(j, m)
            parts = {}
            store_joint(j, lambda c, r: self._from_m(c, j, rel[r], m, 16, parts))

        def by_permutes(j):
            parts = {}

            def part(c, q):
                if (c, q) not in parts:
                    parts[c, q] = self.vload(self.column_at(c, self.k(8 * q)))
                return parts[c, q]

            def look(c, r):
                iv = self.idx[j][r]
                q = [self.permute(part(c, 2 * h), iv, part(c, 2 * h + 1)) for h in range(4)]
                return b.select(self.bit(iv, 32), b.select(self.bit(iv, 16), q[3], q[2]),
                                b.select(self.bit(iv, 16), q[1], q[0]))
            store_joint(j, look)

        for j in range(2):
            with b.if_else(near[j]) as (close, far):
                with close:
                    near_rows(j)
                with far:
                    with b.if_else(b.icmp_signed("==", self.P, self.k(PERMUTE_ROWS + PAD))) as (fits, longer):
                        with fits:
                            by_permutes(j)
                        with longer:
                            by_loads(j)

    def step(self, r_a, h0_v, dt_v, slots_v):
        """``window_step``: the vector step where the windows lie among 16 or
        32 rows (for both joints), else the rows."""
        from numba.core import cgutils
        ir, b = self.ir, self.b
        if not self.avx512:
            self.rows()
            return ir.Constant(ir.IntType(1), 0)
        m, spread = self._spreads()
        near = [b.icmp_signed("<=", spread[j], self.k(16 - 3)) for j in range(2)]
        within = b.and_(*[b.icmp_signed("<=", spread[j], self.k(32 - 3)) for j in range(2)])
        stepped = cgutils.alloca_once(b, ir.IntType(1))  # in the entry block (not once per step)
        with b.if_else(b.and_(near[0], near[1])) as (both, other):
            with both:
                self._vector_step(r_a, h0_v, dt_v, slots_v, m, 16)
                b.store(ir.Constant(ir.IntType(1), 1), stepped)
            with other:
                with b.if_else(within) as (wide, apart):
                    with wide:
                        self._vector_step(r_a, h0_v, dt_v, slots_v, m, 32)
                        b.store(ir.Constant(ir.IntType(1), 1), stepped)
                    with apart:
                        self.rows(near, m)
                        b.store(ir.Constant(ir.IntType(1), 0), stepped)
        return b.load(stepped)

    # -- the step -----------------------------------------------------------
    def _vector_step(self, r_a, h0_v, dt_v, slots_v, m, width):
        """The RK4 step of the 8 lanes, each evaluation's interval chosen in its
        window and its values looked up among the ``width`` (16 or 32) rows
        from m[j]: the expressions of lanes._advance, _step, _accel,
        _cut_force and kernel_laws.lane_force's PPOLY, in their order; the
        results to the rows of the lane state."""
        ir, b, ln, st = self.ir, self.b, self.ln, self.st

        def lookup(c, j, rel):  # column c at the rows m[j] + rel (no stores until the end: LLVM shares the loads)
            return self._from_m(c, j, rel, m, width)

        rel0, bounds = [], []  # per joint: the first interval's row among those from m, the window's bounds
        for j in range(2):
            rel = self._rel(j, m)
            rel0.append(rel[0])
            bounds.append([lookup(0, j, rel[0]), lookup(0, j, rel[1]), lookup(0, j, rel[2]), lookup(1, j, rel[2])])
        one, zero = self.iconst(1), self.iconst(0)

        def law(j, d):
            """lane_force's PPOLY: the force, the bracket's test, the two choices, (a, b, c, e, x0)."""
            w0, w1, w2, w3 = bounds[j]
            up1 = self.cmp(">=", d, w1)
            up2 = self.cmp(">=", d, w2)
            rel = b.add(b.add(rel0[j], b.select(up1, one, zero)), b.select(up2, one, zero))
            a, bb, c, e, x0 = (lookup(col, j, rel) for col in (2, 3, 4, 5, 6))  # x0: the row's origin
            ok = b.and_(b.and_(self.cmp("<=", w0, d), self.cmp("<", d, w3)),
                        self.cmp(">", d, self.const(-float("inf"))))
            t = self.sub(d, x0)
            f = self.add(self.mul(self.add(self.mul(self.add(self.mul(a, t), bb), t), c), t), e)
            return f, ok, (up1, up2, (a, bb, c, e, x0))

        def cut_force(q1, q2, rdel):
            h = self.sub(self.sub(h0, self.add(self.mul(st[8], q1), self.mul(st[9], q2))), rdel)
            f = self.mul(gain, h)
            return self.add(self.const(0.0), self.sel(self.cmp(">", h, self.const(0.0)), f, self.const(0.0)))

        def accel(q1, q2, v1, v2, force):
            F1, ok1, chose1 = law(0, self.add(self.mul(st[4], q1), self.mul(st[5], q2)))
            F2, ok2, chose2 = law(1, self.add(self.mul(st[6], q1), self.mul(st[7], q2)))
            f1 = self.add(F1, self.mul(st[10], self.add(self.mul(st[4], v1), self.mul(st[5], v2))))
            f2 = self.add(F2, self.mul(st[11], self.add(self.mul(st[6], v1), self.mul(st[7], v2))))
            g1 = self.sub(self.mul(st[8], force), self.add(self.mul(st[4], f1), self.mul(st[6], f2)))
            g2 = self.sub(self.mul(st[9], force), self.add(self.mul(st[5], f1), self.mul(st[7], f2)))
            return (self.add(self.mul(st[0], g1), self.mul(st[1], g2)),
                    self.add(self.mul(st[2], g1), self.mul(st[3], g2)), b.and_(ok1, ok2), (chose1, chose2))

        # _advance: the delayed surface at t + dt/2 and t + dt from the ring's stencil
        r = [b.load(b.bitcast(b.gep(r_a.data, [b.add(b.extract_value(slots_v, i), self.l0)]), self.vec.as_pointer()),
                    align=8) for i in range(5)]
        w = [self.load_row(row) for row in (ln._WB0, ln._WB1, ln._WB2, ln._WB3, ln._WC0, ln._WC1, ln._WC2, ln._WC3)]
        rdb = self.add(self.add(self.add(self.mul(w[0], r[0]), self.mul(w[1], r[1])), self.mul(w[2], r[2])),
                       self.mul(w[3], r[3]))
        sh = b.fcmp_unordered("!=", self.load_row(ln._SH), self.const(0.0))  # Python's != on floats
        rc = [self.sel(sh, r[i + 1], r[i]) for i in range(4)]
        rdc = self.add(self.add(self.add(self.mul(w[4], rc[0]), self.mul(w[5], rc[1])), self.mul(w[6], rc[2])),
                       self.mul(w[7], rc[3]))
        # _step
        q1, q2, v1, v2 = (self.load_row(row) for row in (ln._Q1, ln._Q2, ln._V1, ln._V2))
        gain = self.load_row(ln._GAIN)
        h0 = self.splat(h0_v)
        dt = self.splat(dt_v)
        hdt = self.splat(b.fmul(ir.Constant(ir.DoubleType(), 0.5), dt_v))
        a1, a2, ok_a, _ = accel(q1, q2, v1, v2, cut_force(q1, q2, self.load_row(ln._RD)))
        q1b, q2b = self.add(q1, self.mul(hdt, v1)), self.add(q2, self.mul(hdt, v2))
        v1b, v2b = self.add(v1, self.mul(hdt, a1)), self.add(v2, self.mul(hdt, a2))
        b1, b2, ok_b, _ = accel(q1b, q2b, v1b, v2b, cut_force(q1b, q2b, rdb))
        q1c, q2c = self.add(q1, self.mul(hdt, v1b)), self.add(q2, self.mul(hdt, v2b))
        v1c, v2c = self.add(v1, self.mul(hdt, b1)), self.add(v2, self.mul(hdt, b2))
        c1, c2, ok_c, _ = accel(q1c, q2c, v1c, v2c, cut_force(q1c, q2c, rdb))
        q1d, q2d = self.add(q1, self.mul(dt, v1c)), self.add(q2, self.mul(dt, v2c))
        v1d, v2d = self.add(v1, self.mul(dt, c1)), self.add(v2, self.mul(dt, c2))
        e1, e2, ok_e, chose = accel(q1d, q2d, v1d, v2d, cut_force(q1d, q2d, rdc))
        s = self.splat(b.fdiv(dt_v, ir.Constant(ir.DoubleType(), 6.0)))
        two = self.const(2.0)
        new = (self.add(q1, self.mul(s, self.add(self.add(v1, self.mul(two, self.add(v1b, v1c))), v1d))),
               self.add(q2, self.mul(s, self.add(self.add(v2, self.mul(two, self.add(v2b, v2c))), v2d))),
               self.add(v1, self.mul(s, self.add(self.add(a1, self.mul(two, self.add(b1, c1))), e1))),
               self.add(v2, self.mul(s, self.add(self.add(a2, self.mul(two, self.add(b2, c2))), e2))))
        # what the kernel writes after _advance: _keep, the surfaces, _store_j
        for row, v in zip((ln._N1, ln._N2, ln._N3, ln._N4, ln._RDB, ln._RDC), new + (rdb, rdc)):
            self.store_row(row, v)
        ok = b.and_(b.and_(ok_a, ok_b), b.and_(ok_c, ok_e))
        self.store_row(ln._OK, self.sel(ok, self.const(1.0), self.const(0.0)))
        kept = ((ln._LO1, ln._XL1, ln._XH1, ln._CF1), (ln._LO2, ln._XL2, ln._XH2, ln._CF2))
        for j, (lo, xl, xh, cf) in enumerate(kept):
            up1, up2, values = chose[j]
            w0, w1, w2, w3 = bounds[j]
            f = self.first[j]
            self.store_row(lo, self.sel(up2, self.add(f, two), self.sel(up1, self.add(f, self.const(1.0)), f)))
            self.store_row(xl, self.sel(up2, w2, self.sel(up1, w1, w0)))
            self.store_row(xh, self.sel(up2, w3, self.sel(up1, w2, w1)))
            for q in range(5):
                self.store_row(cf + q, values[q])

