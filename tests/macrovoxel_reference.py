"""Spatial-domain macro-voxel compositing: the reference of the paper's Table 4.

The paper (Sec. 4, Table 4) isolates the error of the macro-voxel aggregate
(Eqs. 24, 26, 28) from the error of the Fourier projection sums by computing the
per-subcube sums ``sum D`` with *spatial-domain* summing.  This module does the
same, independently of :mod:`core.render` and :mod:`core.render.fourier_projection`:

* rays and samples are those of the ground-truth ray caster (:mod:`core.render.raycast`):
  pixel-centre rays of the :class:`~core.render.camera.View`, samples at index-space
  distances ``s in step * Z`` inside the support ``[-1, N]`` of the trilinear
  interpolant (zero outside the array);
* each sample is tagged with the subcube it falls in: subcube ``b`` along an axis
  owns voxels ``b n .. b n + n - 1``, i.e. the slab ``[b n - 1/2, b n + n - 1/2)``;
  samples outside the voxel box ``[-1/2, N - 1/2)`` (the interpolant's thin outer
  shell) belong to virtual subcubes of their own and never merge with a real one;
* a ray's *segment* in a subcube is the maximal run of consecutive samples with the
  same tag: its sum ``step * sum D`` and length ``step * (number of samples)``
  (the paper's ``n`` of Eq. 26: the voxels on the ray inside the subcube);
* when the ray leaves a subcube the segment becomes a macro-voxel with
  :func:`core.render.composite.aggregate` and is composited front to back with
  :func:`core.render.composite.composite_front_to_back` (Eqs. 29-30).

Only the transfer-function arithmetic is shared with the renderers (the functions
of :mod:`core.render.composite`), so the reference measures the aggregate approximation
and nothing else.  Closed forms it satisfies (tests/test_macrovoxel_reference.py):
``n = 1`` on axis-aligned views is the ray caster (one sample per macro-voxel);
X-ray is the line integral; the exponential opacity (Eq. 24) is exact for any
``n``, and so is the colour on a constant density.

Everything is vectorised over rays; the only Python loop is over depth steps.
"""

from __future__ import annotations

import numpy as np

from core.render.camera import View
from core.render.composite import aggregate, composite_front_to_back, finish_rgba
from core.render.transfer import TransferFunction

__all__ = ["ray_samples", "macrovoxel_render", "segment_table", "composite_segments"]


def _slab(origins: np.ndarray, u: np.ndarray, shape) -> tuple[np.ndarray, np.ndarray]:
    """Distances where rays ``o + s u`` enter/leave the support box ``[-1, N]``."""
    s_in = np.full(origins.shape[0], -np.inf)
    s_out = np.full(origins.shape[0], np.inf)
    hit = np.ones(origins.shape[0], bool)
    for a in range(3):
        o = origins[:, a]
        if u[a] == 0.0:
            hit &= (o > -1.0) & (o < shape[a])
            continue
        t1 = (-1.0 - o) / u[a]
        t2 = (shape[a] - o) / u[a]
        s_in = np.maximum(s_in, np.minimum(t1, t2))
        s_out = np.minimum(s_out, np.maximum(t1, t2))
    hit &= s_in < s_out
    return np.where(hit, s_in, 1.0), np.where(hit, s_out, 0.0)


def ray_samples(view: View, shape, step: float = 1.0):
    """Ray origins, unit direction, first sample number and sample count per pixel.

    Returns ``(origins (R, 3) float64, u (3,), k0 (R,) float64, count (R,) int64)``;
    sample ``j`` of ray ``r`` is at ``origins[r] + (k0[r] + j) * step * u`` for
    ``0 <= j < count[r]``.  Rays are in pixel order (row-major, row 0 on top).
    """
    o = view.ray_origins().reshape(-1, 3)
    u = view.view_dir
    s_in, s_out = _slab(o, u, shape)
    k0 = np.ceil(s_in / step)
    cnt = np.maximum(np.floor(s_out / step) - k0 + 1, 0).astype(np.int64)
    k0[cnt == 0] = 0.0
    return o, u, k0, cnt


class _Sampler:
    """Trilinear interpolation of the zero-padded volume (zero outside the array)."""

    def __init__(self, density: np.ndarray) -> None:
        d = np.asarray(density, dtype=np.float32)
        self.shape = d.shape
        self.pad = np.zeros(tuple(s + 2 for s in d.shape), np.float32)
        self.pad[1:-1, 1:-1, 1:-1] = d
        self.flat = self.pad.reshape(-1)
        self.strides = np.array([self.pad.shape[1] * self.pad.shape[2], self.pad.shape[2], 1])

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """Density at points ``p`` (M, 3) in array-index coordinates, float32 (M,)."""
        q = np.clip(p + 1.0, 0.0, np.array(self.shape, np.float64) + 1.0)
        f = np.minimum(np.floor(q), np.array(self.shape, np.float64))
        w = q - f
        base = f.astype(np.int64) @ self.strides
        out = np.zeros(p.shape[0], np.float64)
        for corner in range(8):
            o = [(corner >> 2) & 1, (corner >> 1) & 1, corner & 1]
            wt = np.ones(p.shape[0])
            for a in range(3):
                wt *= w[:, a] if o[a] else 1.0 - w[:, a]
            out += wt * self.flat[base + int(np.dot(o, self.strides))]
        return out.astype(np.float32)


def _slab_edges(n: int, slabs: int) -> np.ndarray:
    """Own-voxel edges of the depth slabs (as :meth:`core.render.fourier_projection.ProjectionPlan
    .slab_ranges`): ``round(linspace(0, n, slabs + 1))``."""
    return np.linspace(0, n, slabs + 1).round().astype(np.int64)


def _tags(p: np.ndarray, shape, n: int, slabs: int = 1, axis: int = 0):
    """Subcube tag of each sample: (key unique per real or virtual macro-voxel, codec block id).

    The block id is the C-order number over the codec grid, -1 outside the voxel box.  With
    ``slabs > 1`` each subcube is cut into depth slabs along index ``axis`` and the key
    tells the slabs apart.
    """
    grid = [-(-s // n) for s in shape]
    b = np.floor((p + 0.5) / n).astype(np.int64)
    inside = np.ones(p.shape[0], bool)
    for a in range(3):
        below = p[:, a] < -0.5
        above = p[:, a] >= shape[a] - 0.5
        b[:, a] = np.where(below, -1, np.where(above, grid[a], b[:, a]))
        inside &= ~(below | above)
    key = ((b[:, 0] + 1) * (grid[1] + 2) + (b[:, 1] + 1)) * (grid[2] + 2) + (b[:, 2] + 1)
    if slabs > 1:
        local = np.floor(p[:, axis] + 0.5).astype(np.int64) - b[:, axis] * n
        sl = np.clip(np.searchsorted(_slab_edges(n, slabs), local, side="right") - 1, 0, slabs - 1)
        key = key * slabs + sl
    bid = np.where(inside, (b[:, 0] * grid[1] + b[:, 1]) * grid[2] + b[:, 2], -1)
    return key, bid


def _march(density: np.ndarray, view: View, n: int, step: float, slabs: int = 1):
    """Yield per depth step ``(rays, D, key, bid)`` for the rays that still have a sample."""
    shape = density.shape
    sampler = _Sampler(density)
    o, u, k0, cnt = ray_samples(view, shape, step)
    order = np.argsort(-cnt, kind="stable")  # rays still marching at step j are a prefix
    cnt_sorted = cnt[order]
    for j in range(int(cnt.max(initial=0))):
        m = int(np.searchsorted(-cnt_sorted, -j, side="left"))
        rays = order[:m]
        p = o[rays] + ((k0[rays] + j) * step)[:, None] * u[None, :]
        key, bid = _tags(p, shape, n, slabs, _slab_axis(view))
        yield rays, sampler(p), key, bid


def _slab_axis(view: View) -> int:
    return int(np.argmax(np.abs(view.view_dir)))


def macrovoxel_render(
    density: np.ndarray,
    view: View,
    tf: TransferFunction,
    n: int,
    step: float = 1.0,
    slabs: int = 1,
) -> np.ndarray:
    """Subcube-by-subcube compositing from spatial projection sums (Table 4's method).

    Parameters
    ----------
    density : ndarray (N0, N1, N2)
        Normalised density (as for :func:`core.render.raycast.raycast`).
    view : View
    tf : TransferFunction
    n : int
        Subcube size (>= 1); ``n >= max(shape)`` makes the whole volume one macro-voxel.
    step : float
        Sample spacing (voxels), as the ray caster's.
    slabs : int
        Cut every subcube into this many depth slabs along the index axis most parallel to
        the view (the renderer's ``slabs`` option, same edges): macro-voxels of
        ``n x n x n/slabs`` voxels.  1 (default) is the paper's n^3 macro-voxel.

    Returns
    -------
    ndarray, float32, (H, W, 4): premultiplied RGBA like :func:`core.render.raycast.raycast`.
    """
    if n < 1 or not 1 <= slabs <= n:
        raise ValueError(f"need n >= 1 and 1 <= slabs <= n, got n={n}, slabs={slabs}")
    R = view.width * view.height
    C = 1 if tf.is_grey else 3
    acc_rgb = np.zeros((R, C), np.float32)
    acc_a = np.zeros(R, np.float32)
    cur = np.full(R, np.iinfo(np.int64).min)  # key of the open segment
    seg_sum = np.zeros(R, np.float64)
    seg_cnt = np.zeros(R, np.int64)

    def flush(r: np.ndarray) -> None:
        if r.size == 0:
            return
        rgb, a = aggregate(
            tf,
            (seg_sum[r] * step).astype(np.float32),
            (seg_cnt[r] * step).astype(np.float32),
            compact=True,
        )
        c_in, a_in = acc_rgb[r], acc_a[r]
        composite_front_to_back(c_in, a_in, rgb, a)
        acc_rgb[r], acc_a[r] = c_in, a_in
        seg_sum[r] = 0.0
        seg_cnt[r] = 0

    for rays, d, key, _ in _march(density, view, n, step, slabs):
        leave = (key != cur[rays]) & (seg_cnt[rays] > 0)
        flush(rays[leave])
        cur[rays] = key
        seg_sum[rays] += d
        seg_cnt[rays] += 1
    flush(np.flatnonzero(seg_cnt > 0))
    return finish_rgba(
        tf, acc_rgb.reshape(view.height, view.width, C), acc_a.reshape(view.height, view.width)
    )


def _voxel_records(sampler: _Sampler, p: np.ndarray, shape, n: int, slabs: int = 1, axis: int = 0):
    """Split each sample's trilinear value over its 8 corner voxels' subcubes.

    Returns (sample index, key, block id, weight * D, weight) for the corners that are
    array voxels (the zero padding belongs to no subcube).
    """
    grid = [-(-s // n) for s in shape]
    f = np.floor(p)
    w = p - f
    fi = f.astype(np.int64)
    out = []
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        v = fi + o
        wt = np.prod(np.where(o == 1, w, 1.0 - w), axis=1)
        ok = np.all((v >= 0) & (v < np.array(shape)), axis=1) & (wt > 0)
        idx = np.flatnonzero(ok)
        b = v[idx] // n
        bid = (b[:, 0] * grid[1] + b[:, 1]) * grid[2] + b[:, 2]
        key = ((b[:, 0] + 1) * (grid[1] + 2) + (b[:, 1] + 1)) * (grid[2] + 2) + (b[:, 2] + 1)
        if slabs > 1:
            local = v[idx, axis] - b[:, axis] * n
            key = key * slabs + np.searchsorted(_slab_edges(n, slabs), local, side="right") - 1
        dv = sampler.pad[v[idx, 0] + 1, v[idx, 1] + 1, v[idx, 2] + 1].astype(np.float64)
        out.append((idx, key, bid, wt[idx] * dv, wt[idx]))
    return [np.concatenate(x) for x in zip(*out, strict=True)]


def segment_table(
    density: np.ndarray,
    view: View,
    n: int,
    step: float = 1.0,
    attribution: str = "sample",
    slabs: int = 1,
) -> dict:
    """Every ray segment (pixel, subcube) with its spatial sum and length, for analysis.

    ``attribution="sample"`` (Table 4's reference, as :func:`macrovoxel_render`): a sample
    belongs to the subcube it lies in; the length is ``step`` times the number of samples.
    ``attribution="voxel"``: each trilinear sample is split over the subcubes of its eight
    corner voxels (what a per-subcube projection of the subcube's *own* voxels sums, in
    the trilinear model); the length is the same split of the indicator (the projection of
    the trilinear interpolant of the subcube's indicator), the analogue of the Fourier
    renderer's coverage.

    ``slabs`` cuts subcubes into depth slabs as in :func:`macrovoxel_render`.

    Returns a dict of equal-length arrays, sorted by pixel and then front to back:
    ``pix`` (flat pixel index), ``block`` (codec block id, -1 for the outer shell),
    ``slab`` (0.. in index order along the slab axis), ``sum``, ``length``, ``depth``
    (the macro-voxel centre's depth along the view; segments of one pixel are in
    increasing depth, which is their order along the ray).
    """
    if attribution not in ("sample", "voxel"):
        raise ValueError(f"attribution must be 'sample' or 'voxel', got {attribution!r}")
    shape = density.shape
    grid = [-(-s // n) for s in shape]
    ax = _slab_axis(view)
    sampler = _Sampler(density)
    o, u, k0, cnt = ray_samples(view, shape, step)
    keys, pixs, bids, sums, lens = [], [], [], [], []
    for j in range(int(cnt.max(initial=0))):
        rays = np.flatnonzero(cnt > j)
        p = o[rays] + ((k0[rays] + j) * step)[:, None] * u[None, :]
        if attribution == "sample":
            key, bid = _tags(p, shape, n, slabs, ax)
            keys.append(key)
            pixs.append(rays)
            bids.append(bid)
            sums.append(sampler(p).astype(np.float64) * step)
            lens.append(np.full(rays.shape, float(step)))
        else:
            i, key, bid, wd, wt = _voxel_records(sampler, p, shape, n, slabs, ax)
            keys.append(key)
            pixs.append(rays[i])
            bids.append(bid)
            sums.append(wd * step)
            lens.append(wt * step)
    if not keys:
        z = np.zeros(0, np.int64)
        return {
            "pix": z,
            "block": z,
            "slab": z,
            "sum": z * 1.0,
            "length": z * 1.0,
            "depth": z * 1.0,
        }
    key, pix, bid, sm, ln = (np.concatenate(x) for x in (keys, pixs, bids, sums, lens))
    nkeys = (grid[0] + 2) * (grid[1] + 2) * (grid[2] + 2) * slabs
    uniq, inv = np.unique(pix * nkeys + key, return_inverse=True)
    first = np.zeros(uniq.size, np.int64)
    first[inv] = np.arange(inv.size)
    sm = np.bincount(inv, weights=sm, minlength=uniq.size)
    ln = np.bincount(inv, weights=ln, minlength=uniq.size)
    upix, ukey = np.divmod(uniq, nkeys)
    ukey, usl = np.divmod(ukey, slabs)
    b = np.stack(np.unravel_index(ukey, (grid[0] + 2, grid[1] + 2, grid[2] + 2)), axis=1) - 1
    centre = b * n + (n - 1) / 2.0
    if slabs > 1:
        e = _slab_edges(n, slabs)
        centre[:, ax] = b[:, ax] * n + (e[usl] + e[usl + 1] - 1) / 2.0
    depth = centre @ u
    o2 = np.lexsort((depth, upix))
    return {
        "pix": upix[o2],
        "block": bid[first][o2],
        "slab": usl[o2],
        "sum": sm[o2],
        "length": ln[o2],
        "depth": depth[o2],
    }


def composite_segments(
    tf: TransferFunction,
    pix: np.ndarray,
    sums: np.ndarray,
    lengths: np.ndarray,
    shape_hw: tuple[int, int],
    depth: np.ndarray | None = None,
) -> np.ndarray:
    """Composite macro-voxel segments front to back per pixel (Eqs. 24-30).

    ``pix`` must be sorted with each pixel's segments front to back, or ``depth`` given
    to sort them.  Returns premultiplied RGBA (H, W, 4) float32.
    """
    pix = np.asarray(pix)
    if depth is not None:
        o = np.lexsort((depth, pix))
        pix, sums, lengths = pix[o], np.asarray(sums)[o], np.asarray(lengths)[o]
    H, W = shape_hw
    C = 1 if tf.is_grey else 3
    acc_rgb = np.zeros((H * W, C), np.float32)
    acc_a = np.zeros(H * W, np.float32)
    rgb, a = aggregate(
        tf, np.asarray(sums, np.float32), np.asarray(lengths, np.float32), compact=True
    )
    new = np.r_[True, pix[1:] != pix[:-1]] if pix.size else np.zeros(0, bool)
    start = np.maximum.accumulate(np.where(new, np.arange(pix.size), 0))
    rank = np.arange(pix.size) - start
    for r in range(int(rank.max(initial=-1)) + 1):
        i = np.flatnonzero(rank == r)
        p = pix[i]
        c_in, a_in = acc_rgb[p], acc_a[p]
        composite_front_to_back(c_in, a_in, rgb[i], a[i])
        acc_rgb[p], acc_a[p] = c_in, a_in
    return finish_rgba(tf, acc_rgb.reshape(H, W, C), acc_a.reshape(H, W))
