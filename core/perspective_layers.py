"""Layer compositing for pinhole cameras, on the output image itself.

The orthographic default (:mod:`core.shear_warp`) composites layers of subcubes on a base
plane where every subcube of a layer lands at one sub-pixel phase.  Rays of a pinhole camera
diverge, so there is no such plane; this module runs the same loop (:mod:`core.layers`)
directly on the output pixels:

* **Layers.**  The index axis ``a`` is the one most parallel to the view among those
  along which the eye lies outside the volume's support ``[-1, N_a]``: then every ray
  crosses the planes ``i_a = const`` in one order, and the layers (subcubes with one grid
  index along ``a``) are visited front to back, nearest first.  An eye inside the support
  along every axis (inside the volume) has no such axis; :func:`render_layers_perspective`
  returns ``None`` and the caller composites per subcube.  :func:`core.render.render`
  also composites per subcube when the eye is near (:data:`NEAR_DIAGONALS`).
* **Projections.**  Each tile of subcubes is projected orthographically along the direction
  from the eye to the tile's centre and each subcube is placed at its exact perspective
  position (:class:`core.placement.Placement`, the paper's parallel-ray theorem applied per
  tile), with the tent kernel at the pixel grid's band (``oversample = 1``: the ringing
  of neighbouring subcubes of one tile cancels in the layer's sum) or at twice it
  (``oversample = 2``, closer to the point-sampled ray caster, 4x the slice points).
* **Macro-voxels.**  Each pixel's ray ``p(t) = eye + t K [c + 1/2, r + 1/2, 1]`` crosses a
  layer's voxel extent along ``a`` between two exact ``t``; its path length (Eqs. 26, 28)
  is that segment clipped to the interpolation support across ``a`` and to ``t >= 0``.
* **Depth** is the light-weighted distance from the eye (index-space length).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable

import numpy as np

from . import blocks, codec, layers
from .perspective import PerspectiveView
from .placement import Placement
from .transfer import TransferFunction

__all__ = ["NEAR_DIAGONALS", "is_near", "layer_axis", "render_layers_perspective"]

#: An eye closer to the volume's centre than this many volume diagonals is *near*: each
#: tile's parallel-ray direction is then too far from its rays for layer macro-voxels.
#: Measured on dense 24x20x28 blobs (n = 4, quality ``high``, four eyes): at two diagonals
#: layers beat per-subcube compositing on every eye (MSE 1.96-13.6 against 5.7-23.1); at
#: one diagonal they lose on three of four (8-92 against 1.6-43).
NEAR_DIAGONALS = 1.5


def is_near(view: PerspectiveView, shape: tuple[int, int, int]) -> bool:
    """Whether the eye is within :data:`NEAR_DIAGONALS` volume diagonals of the centre."""
    centre = (np.asarray(shape, np.float64) - 1) / 2.0
    diag = float(np.linalg.norm(np.asarray(shape, np.float64)))
    return bool(np.linalg.norm(view.eye - centre) < NEAR_DIAGONALS * diag)


def layer_axis(view: PerspectiveView, shape: tuple[int, int, int]) -> int | None:
    """The layers' index axis for this eye (module docstring), or ``None`` if the eye is
    inside the volume's support along every axis."""
    centre = (np.asarray(shape, np.float64) - 1) / 2.0
    d = centre - view.eye
    best, score = None, -1.0
    for ax in range(3):
        if -1.0 < view.eye[ax] < shape[ax]:
            continue  # the planes i_a = const would be crossed in both orders
        s = abs(d[ax])
        if s > score:
            best, score = ax, s
    return best


def _pixel_rays(view: PerspectiveView, shape, a: int):
    """Per pixel: support interval ``[lo_t, hi_t]`` across ``a`` (``t >= 0``), ``1 / dir_a``
    and ``|dir|`` (float32 (H, W) each) for rays ``eye + t dir``; rays that never cross the
    layers in the front-to-back direction get an empty interval."""
    dirs = view.ray_directions()  # (H, W, 3) float64
    forward = 1.0 if view.eye[a] <= -1.0 else -1.0
    ok = dirs[..., a] * forward > 0
    lo_t = np.zeros(dirs.shape[:2])
    hi_t = np.full(dirs.shape[:2], np.inf)
    for ax in range(3):
        if ax == a:
            continue
        o, da = view.eye[ax], dirs[..., ax]
        flat = da == 0
        inside = (o > -1.0) & (o < shape[ax])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(flat, -np.inf if inside else np.inf, (-1.0 - o) / da)
            t2 = np.where(flat, np.inf if inside else -np.inf, (shape[ax] - o) / da)
        np.maximum(lo_t, np.minimum(t1, t2), out=lo_t)
        np.minimum(hi_t, np.maximum(t1, t2), out=hi_t)
    lo_t[~ok], hi_t[~ok] = np.inf, -np.inf
    with np.errstate(divide="ignore"):
        inv_da = np.where(ok, 1.0 / np.where(ok, dirs[..., a], 1.0), 0.0)
    step_len = np.linalg.norm(dirs, axis=-1)
    f32 = np.float32
    return lo_t.astype(f32), hi_t.astype(f32), inv_da.astype(f32), step_len.astype(f32)


def render_layers_perspective(
    cv: codec.CompressedVolume,
    view: PerspectiveView,
    tf: TransferFunction,
    *,
    margin: int,
    slabs: int,
    oversample: int = 1,
    skip_empty: bool = True,
    skip_offscreen: bool = True,
    early_termination: bool = True,
    eps: float = 1e-3,
    batch_pixels: int = 1 << 20,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    stats: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Render a pinhole view by layer compositing (module docstring).

    Returns ``(rgb, alpha, depth)`` like :func:`core.shear_warp.render_layers` (``depth``
    the distance from the eye, ``inf`` where nothing is seen), or ``None`` when the eye is
    inside the volume (no layer order exists).  ``stats`` is updated as there.
    """
    a = layer_axis(view, cv.shape)
    if a is None:
        return None
    n = cv.settings.block
    if stats is None:
        stats = defaultdict(float)
    xray = tf.kind == "xray"
    slabs = 1 if xray else min(slabs, n)
    geo = Placement(
        view, cv, "exact", max(2, margin), slabs, "tent", oversample=oversample, slab_axis=a
    )
    H, W = view.height, view.width
    ids = np.arange(cv.empty.size) if not skip_empty else np.asarray(cv.block_ids)
    st, sz = geo.starts(ids)
    if skip_offscreen and len(ids):
        on = (st[:, 0] < W) & (st[:, 0] + sz[:, 1] > 0) & (st[:, 1] < H) & (st[:, 1] + sz[:, 0] > 0)
        centres = blocks.block_origins(cv.grid, n, ids) + (n - 1) / 2.0
        on &= ((centres - view.eye) @ np.linalg.inv(view.pixel_to_ray).T)[:, 2] > 0
        stats["offscreen"] = int(np.count_nonzero(~on))
        ids, st = ids[on], st[on]
    keys = geo.keys(ids)
    own = blocks.block_origins(cv.grid, n, ids).astype(np.float64)
    forward = 1 if view.eye[a] <= -1.0 else -1
    rank = (own[:, a] // n).astype(np.int64) * forward
    lo_t, hi_t, inv_da, step_len = _pixel_rays(view, cv.shape, a)
    stats.update(
        compositing="layers",
        scheme="exact",
        plans=len(geo.plans),
        window=[int(x) for x in sz.max(axis=0)] if len(sz) else [0, 0],
        layer_axis=a,
    )
    setup = layers.LayerSetup(
        ids=ids, own=own, starts=st, keys=keys, plans=geo.plans,
        own_px=geo.own_origin_px(ids, keys), rank=rank, shape=(H, W),
        lo_t=None if xray else lo_t, hi_t=None if xray else hi_t, o_a=float(view.eye[a]),
        inv_da=inv_da, step_len=step_len, axis=a, lattice=0,
    )  # fmt: skip
    acc_rgb, acc_a, dnum, dw = layers.composite_layers(
        cv, tf, setup, terminate=early_termination, eps=eps, batch_pixels=batch_pixels,
        stats=stats, progress=progress, cancel=cancel,
    )  # fmt: skip
    rgb = np.moveaxis(acc_rgb, 0, -1)
    if xray:
        rgb = rgb * np.float32(tf.k)
        return rgb, np.zeros((H, W), np.float32), np.full((H, W), np.inf, np.float32)
    depth = np.full((H, W), np.inf, np.float32)
    seen = dw > 1e-6
    depth[seen] = dnum[seen] / dw[seen] * step_len[seen]
    return np.ascontiguousarray(rgb), acc_a, depth
