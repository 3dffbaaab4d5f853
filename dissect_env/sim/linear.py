"""Linear solvers for the Newton systems K d = b of a batch of tissues.

A solver sees the assembled 3x3-block matrix (a Warp array of block values in the layout of
`assembly.Topology`, rows and columns of constrained nodes replaced by identity) and a
right-hand side that is zero on constrained nodes and on every node of a tissue outside the
solve's mask (the engine's `kernels.newton_rhs` writes it so). `factorize` prepares a tissue's
matrix (a factorization, or a preconditioner), `solve` then solves with it; the Newton engine
may call `solve` several times per `factorize` (chord steps) when that is cheaper. Tissues of a
batch are independent subsystems and are treated as such.

Measured on this project's 2-core shared CPU (timings +-30 % with the other jobs on it) with
``examples/bench_sim.py --compare-linear``: the benchmark tissue (box slab 0.12 x 0.08 x 0.01 m,
22x15x2 cubes, 3,960 tets, 2,910 free DOF), StVK tangent at the 40 mm lift, one solve to 1e-6
relative residual:

=============================================  ==========  ==========
method                                         time        iterations
=============================================  ==========  ==========
level-block Cholesky (`LevelCholeskySolver`)     6.7 ms        1
SciPy SuperLU, MMD_AT_PLUS_A, symmetric mode    24.5 ms        1
SciPy CG + Jacobi, float64                      38.7 ms      408
own block-Jacobi PCG (NumPy) around bsr_mv     107.7 ms      349
warp.optim.linear.cg + block Jacobi, CPU       193.0 ms      350
=============================================  ==========  ==========

OpenBLAS's default two threads make every factorization 2-200 times slower on this shared
machine, so factorizations run with one BLAS thread (`_blas.blas_threads`).

The level-block Cholesky orders the free nodes by breadth-first levels from one end of the
tissue's longest axis: an edge then only joins nodes of the same or neighbouring levels, the
matrix is block tridiagonal, and its Cholesky factor is a chain of dense LAPACK calls (potrf,
trsm, syrk) on blocks as wide as one cross-section of the slab (about 150 DOF here). Thin slabs,
the tissues of this project, are where this shines; a tissue whose levels would be too wide
falls back to SuperLU.

CPU default ("direct"): the level-block Cholesky, 3-6x faster than the next option, with chord
steps (about one factorization per two Newton iterations). CUDA default ("cg"): Warp's batched
conjugate gradient (`warp.optim.linear.cg` with per-tissue `batch_offsets`, so every tissue of
a batch has its own step sizes and stops at its own tolerance) around `warp.sparse.bsr_mv`,
with a 3x3 block-Jacobi preconditioner rebuilt at every Newton iteration (`WarpCGSolver`).
The CUDA choice is not measured here (no GPU on this machine): the benchmark takes
``--linear-solver`` and ``--option`` to compare settings there.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp
import warp.optim.linear as wpl
import warp.sparse as wps
from scipy.linalg import blas, lapack

from dissect_env.sim import kernels
from dissect_env.sim._blas import blas_threads
from dissect_env.sim.assembly import Topology

# Above this many flops (sum of cubed level widths) a tissue uses SuperLU instead.
_LEVEL_FLOP_LIMIT = 2e9


class LinearSolver:
    """Interface of the per-tissue linear solvers (see module docstring)."""

    name = "base"
    #: True when a factorization can be reused for several right-hand sides (chord steps).
    reusable = False

    def set_constraints(self, constrained: np.ndarray, tissues=None) -> None:
        """Per-node constrained flags (N,) of the whole batch for the coming solves; only the
        `tissues` listed (default all) will be solved, the others keep what they had."""

    def factorize(self, values: wp.array, mask: np.ndarray) -> np.ndarray:
        """Prepare the tissues in `mask`; returns (T,) bool, False where K is not SPD."""
        raise NotImplementedError

    def release(self, tissue: int) -> None:
        """Forget what `factorize` kept for one tissue (frees its memory)."""

    def solve(
        self, rhs: wp.array, x: wp.array, mask: np.ndarray, rtol: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """x = K^-1 rhs for the tissues in `mask` (iterative solvers to relative residual
        `rtol`; rhs is zero on the tissues outside `mask`); returns (iterations (T,), ok (T,))."""
        raise NotImplementedError


def scalar_csr_structure(row_ptr: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, ...]:
    """Scalar CSR (indptr, indices) of a 3x3-block pattern, and for each scalar entry its index
    in the flattened (B, 3, 3) block values."""
    nb = cols.size
    n = row_ptr.size - 1
    block_row = np.repeat(np.arange(n), np.diff(row_ptr))
    i = np.arange(3)[None, :, None]
    j = np.arange(3)[None, None, :]
    srow = (3 * block_row[:, None, None] + i + 0 * j).ravel()
    scol = (3 * cols[:, None, None] + j + 0 * i).ravel()
    src = (9 * np.arange(nb)[:, None, None] + 3 * i + j).ravel()
    order = np.lexsort((scol, srow))
    indptr = np.zeros(3 * n + 1, dtype=np.int64)
    np.cumsum(np.bincount(srow, minlength=3 * n), out=indptr[1:])
    return indptr.astype(np.int32), scol[order].astype(np.int32), src[order]


# ------------------------------------------------------------------------ level Cholesky
class _LevelPlan:
    """Ordering and dense-block layout of one tissue's free DOFs for the level Cholesky."""

    def __init__(
        self,
        free: np.ndarray,
        level: np.ndarray,
        row_ptr: np.ndarray,
        cols: np.ndarray,
        block_base: int,
    ):
        n_levels = int(level.max()) + 1
        order = np.lexsort((free, level))  # free-node positions sorted by level
        lvl_nodes = free[order]
        lvl_of = level[order]
        sizes = 3 * np.bincount(lvl_of, minlength=n_levels)
        starts = np.concatenate([[0], np.cumsum(sizes)])
        self.sizes = sizes
        self.dof = (3 * lvl_nodes[:, None] + np.arange(3)).ravel()  # local DOF per position
        # Column-major dense blocks in one buffer: D_l (s_l x s_l), then B_l (s_{l+1} x s_l).
        d_off = np.zeros(n_levels, dtype=np.int64)
        b_off = np.zeros(max(n_levels - 1, 0), dtype=np.int64)
        pos = 0
        for lv in range(n_levels):
            d_off[lv] = pos
            pos += sizes[lv] * sizes[lv]
            if lv + 1 < n_levels:
                b_off[lv] = pos
                pos += sizes[lv + 1] * sizes[lv]
        self.buffer_size = int(pos)
        self.d_off, self.b_off, self.starts = d_off, b_off, starts
        self.flops = float((sizes.astype(np.float64) ** 3).sum())

        # Where each block entry of the tissue's BSR values goes.
        n_nodes = row_ptr.size - 1
        where_level = np.full(n_nodes, -1, dtype=np.int64)
        where_pos = np.full(n_nodes, -1, dtype=np.int64)
        where_level[lvl_nodes] = lvl_of
        where_pos[lvl_nodes] = np.arange(lvl_nodes.size) - starts[lvl_of] // 3
        brow = np.repeat(np.arange(n_nodes), np.diff(row_ptr))
        li, lj = where_level[brow], where_level[cols]
        keep = (li >= 0) & (lj >= 0) & ((li == lj) | (li == lj + 1))
        if np.any((li >= 0) & (lj >= 0) & (np.abs(li - lj) > 1)):
            raise RuntimeError("level structure is not block tridiagonal")
        blocks = np.flatnonzero(keep)
        li, lj = li[blocks], lj[blocks]
        pi, pj = where_pos[brow[blocks]], where_pos[cols[blocks]]
        a = np.arange(3)[None, :, None]
        b = np.arange(3)[None, None, :]
        row = 3 * pi[:, None, None] + a
        col = 3 * pj[:, None, None] + b
        same = li == lj
        base = np.empty(blocks.size, dtype=np.int64)
        base[same] = d_off[lj[same]]
        base[~same] = b_off[lj[~same]]
        nrows = np.where(same, sizes[lj], sizes[np.minimum(lj + 1, n_levels - 1)])
        self.dst = (base[:, None, None] + row + col * nrows[:, None, None]).ravel()
        self.src = (9 * (blocks + block_base)[:, None, None] + 3 * a + b).ravel()
        self.n_levels = n_levels


def _levels(
    free: np.ndarray, row_ptr: np.ndarray, cols: np.ndarray, nodes: np.ndarray
) -> np.ndarray:
    """Breadth-first levels of the free-node graph, started from the nodes at one end of the
    longest principal axis."""
    pts = nodes[free].astype(np.float64)
    centred = pts - pts.mean(axis=0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0] if free.size > 2 else np.eye(3)[0]
    s = centred @ axis
    n_nodes = row_ptr.size - 1
    is_free = np.zeros(n_nodes, dtype=bool)
    is_free[free] = True
    local = np.full(n_nodes, -1, dtype=np.int64)
    local[free] = np.arange(free.size)
    brow = np.repeat(np.arange(n_nodes), np.diff(row_ptr))
    keep = is_free[brow] & is_free[cols]
    graph = sp.csr_matrix(
        (np.ones(int(keep.sum()), dtype=np.int8), (local[brow[keep]], local[cols[keep]])),
        shape=(free.size,) * 2,
    )
    # Start from every free node within one mean edge of the extreme end (a planar front).
    edge = np.abs(s[graph.indices] - np.repeat(s, np.diff(graph.indptr))).mean()
    level = np.full(free.size, -1, dtype=np.int64)
    frontier = np.flatnonzero(s <= s.min() + 0.5 * edge)
    lv = 0
    while frontier.size:
        level[frontier] = lv
        nb = np.unique(graph[frontier].indices)
        frontier = nb[level[nb] < 0]
        lv += 1
        if frontier.size == 0 and (level < 0).any():
            # A disconnected piece: continue from its own extreme node.
            rest = np.flatnonzero(level < 0)
            frontier = rest[[int(np.argmin(s[rest]))]]
    return level


class LevelCholeskySolver(LinearSolver):
    """Dense block-tridiagonal Cholesky per tissue on CPU, SuperLU where levels are too wide."""

    name = "direct"
    reusable = True

    def __init__(self, topo: Topology, nodes: np.ndarray):
        self.topo = topo
        self.nodes = nodes
        T = topo.num_tissues
        self.constrained = np.zeros(topo.num_nodes, dtype=np.int32)
        self.plans: list = [None] * T
        self.plan_cache: list[dict] = [{} for _ in range(T)]
        self.factors: list = [None] * T
        self.superlu = SuperLUSolver(topo)

    def release(self, tissue: int) -> None:
        self.factors[tissue] = None
        self.superlu.release(tissue)

    def set_constraints(self, constrained: np.ndarray, tissues=None) -> None:
        self.constrained = constrained
        self.superlu.set_constraints(constrained)
        for t in range(self.topo.num_tissues) if tissues is None else tissues:
            n0, n1 = self.topo.node_offsets[t], self.topo.node_offsets[t + 1]
            cons = constrained[n0:n1]
            key = hash(cons.tobytes())
            plan = self.plan_cache[t].get(key)
            if plan is None:
                b0, b1 = self.topo.block_offsets[t], self.topo.block_offsets[t + 1]
                row_ptr = self.topo.row_ptr[n0 : n1 + 1] - b0
                cols = self.topo.cols[b0:b1] - n0
                free = np.flatnonzero(cons == 0)
                if free.size == 0:
                    plan = "empty"
                else:
                    level = _levels(free, row_ptr, cols, self.nodes[n0:n1])
                    plan = _LevelPlan(free, level, row_ptr, cols, int(b0))
                    if plan.flops > _LEVEL_FLOP_LIMIT:
                        plan = "superlu"
                if len(self.plan_cache[t]) > 8:
                    self.plan_cache[t].clear()
                self.plan_cache[t][key] = plan
            if plan is not self.plans[t]:
                self.factors[t] = None
            self.plans[t] = plan

    def factorize(self, values, mask):
        vals = values.numpy().reshape(-1)
        ok = np.ones(mask.size, dtype=bool)
        lu_mask = np.zeros(mask.size, dtype=bool)
        with blas_threads(1):
            for t in np.flatnonzero(mask):
                plan = self.plans[t]
                if plan == "superlu":
                    lu_mask[t] = True
                    continue
                if plan == "empty":
                    self.factors[t] = "empty"
                    continue
                buf = np.zeros(plan.buffer_size)
                buf[plan.dst] = vals[plan.src]
                ok[t] = self._factor_levels(plan, buf)
                self.factors[t] = buf if ok[t] else None
        if lu_mask.any():
            ok &= self.superlu.factorize(values, lu_mask) | ~lu_mask
        return ok

    @staticmethod
    def _views(plan: _LevelPlan, buf: np.ndarray, lv: int):
        s = plan.sizes
        d = buf[plan.d_off[lv] : plan.d_off[lv] + s[lv] * s[lv]].reshape((s[lv], s[lv]), order="F")
        if lv + 1 < plan.n_levels:
            o = plan.b_off[lv]
            b = buf[o : o + s[lv + 1] * s[lv]].reshape((s[lv + 1], s[lv]), order="F")
        else:
            b = None
        return d, b

    def _factor_levels(self, plan: _LevelPlan, buf: np.ndarray) -> bool:
        for lv in range(plan.n_levels):
            d, b = self._views(plan, buf, lv)
            _, info = lapack.dpotrf(d, lower=1, clean=0, overwrite_a=1)
            if info != 0:
                return False
            if b is not None:
                blas.dtrsm(1.0, d, b, side=1, lower=1, trans_a=1, overwrite_b=1)
                d_next, _ = self._views(plan, buf, lv + 1)
                blas.dsyrk(-1.0, b, beta=1.0, c=d_next, lower=1, overwrite_c=1)
        return True

    def solve(self, rhs, x, mask, rtol=None):
        b_all = rhs.numpy()
        out = x.numpy()
        iters = np.zeros(mask.size, dtype=np.int64)
        ok = np.ones(mask.size, dtype=bool)
        lu_mask = np.zeros(mask.size, dtype=bool)
        with blas_threads(1):
            for t in np.flatnonzero(mask):
                plan, buf = self.plans[t], self.factors[t]
                n0, n1 = self.topo.node_offsets[t], self.topo.node_offsets[t + 1]
                if plan == "superlu":
                    lu_mask[t] = True
                    continue
                if buf is None:
                    ok[t] = False
                    continue
                sol = np.zeros(3 * (n1 - n0))
                if plan != "empty":
                    b = b_all[n0:n1].reshape(-1).astype(np.float64)[plan.dof]
                    sol[plan.dof] = self._solve_levels(plan, buf, b)
                if not np.isfinite(sol).all():
                    ok[t] = False
                    continue
                out[n0:n1] = sol.reshape(-1, 3)
                iters[t] = 1
        if lu_mask.any():
            it2, ok2 = self.superlu.solve(rhs, x, lu_mask)
            iters = np.where(lu_mask, it2, iters)
            ok = np.where(lu_mask, ok2, ok)
        return iters, ok

    def _solve_levels(self, plan: _LevelPlan, buf: np.ndarray, b: np.ndarray) -> np.ndarray:
        st = plan.starts
        y = b.copy()
        prev = None
        for lv in range(plan.n_levels):
            d, _ = self._views(plan, buf, lv)
            seg = y[st[lv] : st[lv + 1]]
            if prev is not None:
                _, w_prev = self._views(plan, buf, lv - 1)
                seg -= w_prev @ prev
            seg[:] = blas.dtrsv(d, seg, lower=1)
            prev = seg
        nxt = None
        for lv in range(plan.n_levels - 1, -1, -1):
            d, w = self._views(plan, buf, lv)
            seg = y[st[lv] : st[lv + 1]]
            if nxt is not None:
                seg -= w.T @ nxt
            seg[:] = blas.dtrsv(d, seg, lower=1, trans=1)
            nxt = seg
        return y


# ------------------------------------------------------------------------ SuperLU
class SuperLUSolver(LinearSolver):
    """SciPy SuperLU per tissue (CPU), the general-purpose fallback of the level Cholesky."""

    name = "superlu"
    reusable = True

    def __init__(self, topo: Topology):
        self.topo = topo
        self.parts = []
        for t in range(topo.num_tissues):
            n0, n1 = topo.node_offsets[t], topo.node_offsets[t + 1]
            b0 = topo.block_offsets[t]
            row_ptr = topo.row_ptr[n0 : n1 + 1] - b0
            cols = topo.cols[b0 : topo.block_offsets[t + 1]] - n0
            indptr, indices, src = scalar_csr_structure(row_ptr, cols)
            self.parts.append((int(n0), int(n1), indptr, indices, src + 9 * int(b0)))
        self.factors: list = [None] * topo.num_tissues

    def release(self, tissue: int) -> None:
        self.factors[tissue] = None

    def factorize(self, values, mask):
        vals = values.numpy().reshape(-1)
        ok = np.ones(mask.size, dtype=bool)
        with blas_threads(1):
            for t in np.flatnonzero(mask):
                n0, n1, indptr, indices, src = self.parts[t]
                # The matrix is symmetric, so the CSR arrays read as CSC describe the same matrix.
                a = sp.csc_matrix(
                    (vals[src].astype(np.float64), indices, indptr), shape=(3 * (n1 - n0),) * 2
                )
                try:
                    self.factors[t] = spla.splu(
                        a,
                        permc_spec="MMD_AT_PLUS_A",
                        diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True},
                    )
                except RuntimeError:  # exactly singular
                    self.factors[t] = None
                    ok[t] = False
        return ok

    def solve(self, rhs, x, mask, rtol=None):
        b_all = rhs.numpy()
        out = x.numpy()
        iters = np.zeros(mask.size, dtype=np.int64)
        ok = np.ones(mask.size, dtype=bool)
        with blas_threads(1):
            for t in np.flatnonzero(mask):
                n0, n1 = self.parts[t][:2]
                lu = self.factors[t]
                if lu is None:
                    ok[t] = False
                    continue
                sol = lu.solve(b_all[n0:n1].reshape(-1).astype(np.float64))
                if not np.isfinite(sol).all():
                    ok[t] = False
                    continue
                out[n0:n1] = sol.reshape(-1, 3)
                iters[t] = 1
        return iters, ok


# ------------------------------------------------------------------------ Warp CG
class WarpCGSolver(LinearSolver):
    """Batched preconditioned CG of `warp.optim.linear` over a `warp.sparse` BSR matrix.

    One CG runs over the whole batch with per-tissue step sizes (`batch_offsets`); a tissue
    whose residual reaches its tolerance stops moving while the others go on. Iterations are
    counted for the batch as a whole. Works on CPU and CUDA.

    With `skip_idle`, the matrix products skip the rows of the tissues outside a solve's mask
    (those that take no Newton step in this iteration; `kernels.masked_block_mv`): their
    right-hand side is zero (see `LinearSolver.solve`), which CG leaves at zero, so in a batch
    whose tissues have mostly converged the few still iterating no longer pay for all the
    others' rows.
    """

    name = "cg"
    reusable = False

    def __init__(
        self,
        topo: Topology,
        device,
        rtol: float = 1e-3,
        max_iterations: int = 2000,
        check_every: int = 10,
        use_cuda_graph: bool = True,
        force_permutation: bool = False,
        skip_idle: bool = True,
    ):
        self.topo = topo
        self.device = device
        self.skip_idle = bool(skip_idle)
        n = topo.num_nodes
        counts = np.diff(topo.node_offsets)
        self.node_tissue = wp.array(
            np.repeat(np.arange(counts.size), counts).astype(np.int32), dtype=int, device=device
        )
        self.active = wp.ones(counts.size, dtype=int, device=device)
        rows = wp.array(topo.block_row, dtype=int, device=device)
        cols = wp.array(topo.cols, dtype=int, device=device)
        vals = wp.zeros(topo.num_blocks, dtype=wp.mat33, device=device)
        self.matrix = wps.bsr_from_triplets(n, n, rows, cols, vals, prune_numerical_zeros=False)
        offsets = self.matrix.offsets.numpy()[: n + 1].astype(np.int64)
        columns = self.matrix.columns.numpy()[: topo.num_blocks].astype(np.int64)
        self.permutation = None
        same = np.array_equal(offsets, topo.row_ptr) and np.array_equal(columns, topo.cols)
        diag_index = topo.diag_index
        if force_permutation or not same:
            # warp.sparse stores the blocks in another order: copy through a permutation.
            w_rows = np.repeat(np.arange(n), np.diff(offsets))
            order = np.lexsort((columns, w_rows))
            mine = np.lexsort((topo.cols, topo.block_row))
            perm = np.empty(topo.num_blocks, dtype=np.int32)
            perm[order] = mine  # warp block order[i] takes my block mine[i]
            self.permutation = wp.array(perm, dtype=int, device=device)
            inverse = np.empty_like(perm)
            inverse[perm] = np.arange(perm.size, dtype=np.int32)
            diag_index = inverse[topo.diag_index]
        self.values = self.matrix.values
        self.inv_diag = wp.zeros(n, dtype=wp.mat33, device=device)
        self.diag_index = wp.array(diag_index, dtype=int, device=device)
        batch_offsets = wp.array(3 * topo.node_offsets.astype(np.int32), dtype=int, device=device)
        max_len = int(3 * np.diff(topo.node_offsets).max())
        mat = self.matrix

        def a_mv(x, y, z, alpha, beta):
            if self.skip_idle:
                wp.launch(
                    kernels.masked_block_mv,
                    dim=n,
                    device=device,
                    inputs=[
                        mat.offsets,
                        mat.columns,
                        mat.values,
                        self.node_tissue,
                        self.active,
                        x,
                        y,
                        z,
                        float(alpha),
                        float(beta),
                    ],
                )
                return
            if z.ptr != y.ptr and beta != 0.0:
                wp.copy(src=y, dest=z)
            wps.bsr_mv(mat, x, z, alpha, beta)

        def m_mv(x, y, z, alpha, beta):
            wp.launch(
                kernels.block_diag_mv,
                dim=n,
                device=device,
                inputs=[self.inv_diag, x, y, z, float(alpha), float(beta)],
            )

        shape = (3 * n, 3 * n)
        self.op = wpl.LinearOperator(
            shape, wp.mat33, device, a_mv, batch_offsets=batch_offsets, max_batch_length=max_len
        )
        self.precond = wpl.LinearOperator(
            shape, wp.mat33, device, m_mv, batch_offsets=batch_offsets, max_batch_length=max_len
        )
        self.rhs = wp.zeros(n, dtype=wp.vec3, device=device)
        self.x = wp.zeros(n, dtype=wp.vec3, device=device)
        self.state = wpl.cg(
            self.op,
            self.rhs,
            self.x,
            tol=rtol,
            atol=0.0,
            maxiter=max_iterations,
            M=self.precond,
            check_every=check_every,
            use_cuda_graph=use_cuda_graph,
            run=False,
        )

    def factorize(self, values, mask):
        if self.permutation is not None:
            wp.launch(
                kernels.permute_blocks,
                dim=self.topo.num_blocks,
                device=self.device,
                inputs=[values, self.permutation, self.values],
            )
        elif values.ptr != self.values.ptr:
            wp.copy(self.values, values, count=self.topo.num_blocks)
        wp.launch(
            kernels.block_jacobi_inverse,
            dim=self.topo.num_nodes,
            device=self.device,
            inputs=[self.values, self.diag_index, self.inv_diag],
        )
        return np.ones(mask.size, dtype=bool)

    def solve(self, rhs, x, mask, rtol=None):
        if rtol is not None:
            self.state._tol = float(rtol)  # read at every call by warp's CG
        wp.copy(self.rhs, rhs)
        if self.skip_idle:
            self.active.assign(np.asarray(mask, dtype=np.int32))
        self.x.zero_()
        result = self.state(b=self.rhs, x=self.x)
        it = result[0]
        it = int(it.numpy()[0]) if isinstance(it, wp.array) else int(it)
        wp.copy(x, self.x)
        return np.where(mask, it, 0), np.ones(mask.size, dtype=bool)


def make_linear_solver(
    name: str,
    topo: Topology,
    nodes: np.ndarray,
    device,
    rtol: float = 1e-3,
    max_iterations: int = 2000,
    skip_idle: bool = True,
) -> LinearSolver:
    """Build the solver `name` ("auto", "direct", "superlu" or "cg") for `topo` on `device`
    (`skip_idle`: see `WarpCGSolver`)."""
    dev = wp.get_device(device)
    if name == "auto":
        name = "cg" if dev.is_cuda else "direct"
    if name in ("direct", "superlu") and dev.is_cuda:
        raise ValueError(f"linear_solver: {name!r} runs on CPU only; use 'cg' on CUDA")
    if name == "direct":
        return LevelCholeskySolver(topo, nodes)
    if name == "superlu":
        return SuperLUSolver(topo)
    if name == "cg":
        return WarpCGSolver(
            topo, dev, rtol=rtol, max_iterations=max_iterations, skip_idle=skip_idle
        )
    raise ValueError(f"linear_solver: expected 'auto', 'direct', 'superlu' or 'cg', got {name!r}")
