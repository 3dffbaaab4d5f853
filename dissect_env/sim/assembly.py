"""Sparsity pattern and gather lists of the FEM system, for one tissue or a batch of them.

The tangent is a 3x3-block sparse (BSR) matrix with one block per pair of nodes that share a
tet. Instead of scattering element blocks with atomics, every matrix block and every nodal force
is summed from a precomputed list of the element contributions that land on it (a CSR "gather
list"), so assembly is deterministic on CPU and GPU alike. A batch is the disjoint union of its
tissues: indices are offset, nothing is shared, and each tissue's rows stay contiguous.
"""

from __future__ import annotations

import itertools
import weakref
from dataclasses import dataclass

import numpy as np

from dissect_env.tissue.mesh import TetMesh


@dataclass(frozen=True, eq=False)
class Topology:
    """Index arrays of one tissue or of a concatenated batch (all int32 unless stated).

    Attributes:
        num_nodes: N.
        nodes: (N, 3) float32 rest positions.
        tets: (M, 4) node indices.
        dm_inv: (M, 3, 3) float32 inverse rest edge matrices [X1-X0, X2-X0, X3-X0]^-1.
        vol: (M,) float32 rest volumes.
        row_ptr: (N+1,) BSR row offsets; cols: (B,) block columns; block_row: (B,) block rows.
        diag_index: (N,) index of each node's diagonal block.
        blk_ptr, blk_src: gather list of blocks; entry e*16 + a*4 + b is tet e's block (a, b).
        node_ptr, node_src: gather list of nodes; entry e*4 + a is tet e's local node a.
        node_offsets, tet_offsets, block_offsets: (T+1,) where each tissue's range starts.
    """

    num_nodes: int
    nodes: np.ndarray
    tets: np.ndarray
    dm_inv: np.ndarray
    vol: np.ndarray
    row_ptr: np.ndarray
    cols: np.ndarray
    block_row: np.ndarray
    diag_index: np.ndarray
    blk_ptr: np.ndarray
    blk_src: np.ndarray
    node_ptr: np.ndarray
    node_src: np.ndarray
    node_offsets: np.ndarray
    tet_offsets: np.ndarray
    block_offsets: np.ndarray

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def num_blocks(self) -> int:
        return int(self.cols.shape[0])

    @property
    def num_tissues(self) -> int:
        return int(self.node_offsets.shape[0] - 1)


_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _ptr(counts: np.ndarray) -> np.ndarray:
    ptr = np.zeros(counts.size + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    return ptr


def mesh_topology(mesh: TetMesh) -> Topology:
    """Topology of one mesh; cached per mesh object (meshes are immutable)."""
    cached = _CACHE.get(mesh)
    if cached is not None:
        return cached
    n, tets = mesh.num_nodes, mesh.tets.astype(np.int64)
    m = tets.shape[0]
    x = mesh.nodes.astype(np.float64)
    dm = np.stack([x[tets[:, k]] - x[tets[:, 0]] for k in (1, 2, 3)], axis=2)
    vol = np.linalg.det(dm) / 6.0
    dm_inv = np.linalg.inv(dm)

    rows = np.repeat(tets, 4, axis=1).ravel()  # (M*16,) row node of block (a, b)
    cols = np.tile(tets, (1, 4)).ravel()  # column node
    keys, inverse = np.unique(rows * n + cols, return_inverse=True)
    inverse = inverse.ravel()
    b_row, b_col = keys // n, keys % n
    row_ptr = _ptr(np.bincount(b_row, minlength=n))
    blk_src = np.argsort(inverse, kind="stable")
    blk_ptr = _ptr(np.bincount(inverse, minlength=keys.size))
    diag = np.flatnonzero(b_row == b_col)
    node_flat = tets.ravel()
    node_src = np.argsort(node_flat, kind="stable")
    node_ptr = _ptr(np.bincount(node_flat, minlength=n))
    i32 = np.int32
    topo = Topology(
        num_nodes=n,
        nodes=mesh.nodes,
        tets=tets.astype(i32),
        dm_inv=dm_inv.astype(np.float32),
        vol=vol.astype(np.float32),
        row_ptr=row_ptr.astype(i32),
        cols=b_col.astype(i32),
        block_row=b_row.astype(i32),
        diag_index=diag.astype(i32),
        blk_ptr=blk_ptr.astype(i32),
        blk_src=blk_src.astype(i32),
        node_ptr=node_ptr.astype(i32),
        node_src=node_src.astype(i32),
        node_offsets=np.array([0, n], dtype=i32),
        tet_offsets=np.array([0, m], dtype=i32),
        block_offsets=np.array([0, keys.size], i32),
    )
    _CACHE[mesh] = topo
    return topo


def concatenate(parts: list[Topology]) -> Topology:
    """Disjoint union of single-tissue topologies, in order."""
    if len(parts) == 1:
        return parts[0]
    n_off = _ptr(np.array([p.num_nodes for p in parts]))
    t_off = _ptr(np.array([p.num_tets for p in parts]))
    b_off = _ptr(np.array([p.num_blocks for p in parts]))
    src_b = _ptr(np.array([p.blk_src.size for p in parts]))
    src_n = _ptr(np.array([p.node_src.size for p in parts]))

    def cat(name, shift=None, drop_first=False):
        # One concatenation and one add of each part's shift, repeated over its rows (a loop
        # of per-part conversions costs most of a rebuild of hundreds of tissues).
        arrays = [getattr(p, name) for p in parts]
        if drop_first:
            arrays = arrays[:1] + [a[1:] for a in arrays[1:]]
        out = np.concatenate(arrays).astype(np.int32, copy=False)
        if shift is not None:
            if shift[-1] >= 2**31:  # a part's entries stay below its own extent
                raise ValueError(f"{name}: the batch is too large for int32 indices")
            rows = np.repeat(shift[: len(parts)].astype(np.int32), [a.shape[0] for a in arrays])
            out += rows.reshape((-1,) + (1,) * (out.ndim - 1))
        return out

    return Topology(
        num_nodes=int(n_off[-1]),
        nodes=np.concatenate([p.nodes for p in parts]),
        tets=cat("tets", n_off),
        dm_inv=np.concatenate([p.dm_inv for p in parts]),
        vol=np.concatenate([p.vol for p in parts]),
        row_ptr=cat("row_ptr", b_off, drop_first=True),
        cols=cat("cols", n_off),
        block_row=cat("block_row", n_off),
        diag_index=cat("diag_index", b_off),
        blk_ptr=cat("blk_ptr", src_b, drop_first=True),
        blk_src=cat("blk_src", 16 * t_off),
        node_ptr=cat("node_ptr", src_n, drop_first=True),
        node_src=cat("node_src", 4 * t_off),
        node_offsets=n_off.astype(np.int32),
        tet_offsets=t_off.astype(np.int32),
        block_offsets=b_off.astype(np.int32),
    )


def chunk_ranges(offsets: np.ndarray, chunk: int) -> tuple[np.ndarray, ...]:
    """Split each segment [offsets[i], offsets[i+1]) into chunks of at most `chunk` entries.

    Returns (chunk_lo, chunk_hi, seg_lo, seg_hi): chunk bounds, and for each segment the range
    of its chunks. Chunks never straddle segments, so a segment's sum does not depend on its
    neighbours (batched sums equal single-tissue sums bit for bit).
    """
    lo, hi, s_lo, s_hi = [], [], [], []
    count = 0
    for a, b in itertools.pairwise(offsets):
        starts = np.arange(a, max(b, a + 1), chunk)
        lo.append(starts)
        hi.append(np.minimum(starts + chunk, b))
        s_lo.append(count)
        count += starts.size
        s_hi.append(count)
    i32 = np.int32
    return (
        np.concatenate(lo).astype(i32),
        np.concatenate(hi).astype(i32),
        np.array(s_lo, dtype=i32),
        np.array(s_hi, dtype=i32),
    )
