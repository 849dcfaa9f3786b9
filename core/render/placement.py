"""Where subcubes land in the image: one affine projection plan, or one per tile of subcubes.

Orthographic views place every subcube with one plan (:mod:`core.render.fourier_projection`).
For a pinhole camera (:class:`core.render.perspective.PerspectiveView`) the projection-slice
theorem needs parallel rays, so each tile of subcubes (at most 4 per axis) is projected
orthographically along the direction from the eye to the tile's centre, with the local
affine approximation (Jacobian) of the camera there, and each subcube is placed at its own
exact perspective position.  The error of this approximation grows with the angle a tile
subtends at the eye; the benchmarks measure it against perspective ray casting.
"""

from __future__ import annotations

import numpy as np

from .. import codec
from ..codec import blocks
from ..errors import CvrSettingsError
from . import fourier_projection
from .camera import View
from .perspective import PerspectiveView

__all__ = ["Placement"]


class Placement:
    """Where subcubes land: one affine plan (orthographic) or one per tile (perspective).

    For a :class:`~core.render.perspective.PerspectiveView` each tile of subcubes is projected
    orthographically along the direction from the eye to the tile's centre, with the local
    affine approximation (Jacobian) of the camera there; each subcube is placed at its own
    exact perspective position.
    """

    def __init__(
        self,
        view,
        cv: codec.CompressedVolume,
        scheme: str,
        pad: int,
        slabs: int = 1,
        kernel: str = "band",
    ):
        self.view = view
        self.cv = cv
        n = cv.settings.block
        self.n = n
        self.persp = isinstance(view, PerspectiveView)
        W, H = view.width, view.height
        if not self.persp:
            self.plans = {
                0: fourier_projection.plan_projection(
                    view, n, cv.settings.overlap, scheme, pad, slabs, kernel
                )
            }
            return
        self.kinv = np.linalg.inv(view.pixel_to_ray)
        grid = np.asarray(cv.grid)
        self.tile = max(1, int(np.ceil(grid.max() / 4)))
        tg = -(-grid // self.tile)
        self.tile_grid = tuple(int(x) for x in tg)
        self.plans = {}
        for key in range(int(np.prod(tg))):
            t = np.asarray(np.unravel_index(key, self.tile_grid))
            lo_b = t * self.tile
            hi_b = np.minimum(lo_b + self.tile, grid)
            centre = (lo_b + hi_b) / 2.0 * n - 0.5
            d = centre - view.eye
            if np.linalg.norm(d) < 1e-6 * n:
                raise CvrSettingsError(
                    f"the pinhole eye is at the centre {np.round(centre, 2).tolist()} of a tile "
                    "of subcubes, where per-subcube compositing has no projection direction; "
                    "move the camera out of the volume (or a little), use a layer quality "
                    "(fast, balanced or high) or the raycast method"
                )
            J = self._jacobian(centre)
            dn = d / np.linalg.norm(d)
            linv = np.vstack([J, dn])
            L = np.linalg.inv(linv)
            M = np.eye(4)
            M[:3, :3] = L
            M[:3, 3] = centre - L @ np.r_[self._pi(centre), 0.0]
            self.plans[key] = fourier_projection.plan_projection(
                View(M, W, H), n, cv.settings.overlap, scheme, pad, slabs, kernel
            )

    def _pi(self, x: np.ndarray) -> np.ndarray:
        h = (np.asarray(x, np.float64) - self.view.eye) @ self.kinv.T
        return h[..., :2] / h[..., 2:3]

    def _jacobian(self, x: np.ndarray) -> np.ndarray:
        h = (x - self.view.eye) @ self.kinv.T
        return (self.kinv[:2] - np.outer(h[:2] / h[2], self.kinv[2])) / h[2]

    def keys(self, ids: np.ndarray) -> np.ndarray:
        if not self.persp:
            return np.zeros(len(ids), dtype=np.int64)
        b = np.stack(np.unravel_index(ids, self.cv.grid), axis=-1) // self.tile
        return np.ravel_multi_index(tuple(b.T), self.tile_grid)

    def own_origin_px(self, ids: np.ndarray, keys: np.ndarray) -> np.ndarray:
        own0 = blocks.block_origins(self.cv.grid, self.n, ids).astype(np.float64)
        if not self.persp:
            pl = self.plans[0]
            return ((own0 - self.view.pixel_to_index[:3, 3]) @ pl.linv.T)[:, :2]
        centre = own0 + (self.n - 1) / 2.0
        out = np.empty((len(ids), 2))
        for key in np.unique(keys):
            sel = keys == key
            J = self.plans[int(key)].linv[:2]
            out[sel] = self._pi(centre[sel]) + (own0[sel] - centre[sel]) @ J.T
        return out

    def starts(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Window start pixels (B, 2) and window sizes (B, 2: rows, cols)."""
        keys = self.keys(ids)
        q = self.own_origin_px(ids, keys)
        st = np.empty((len(ids), 2), dtype=np.int64)
        size = np.empty((len(ids), 2), dtype=np.int64)
        for key in np.unique(keys):
            sel = keys == key
            pl = self.plans[int(key)]
            st[sel] = fourier_projection.window_starts(pl, q[sel])
            size[sel] = pl.size
        return st, size

    def order(self, ids: np.ndarray) -> np.ndarray:
        """Front-to-back order: centre depth along the view (ortho) or distance to the eye."""
        centres = blocks.block_origins(self.cv.grid, self.n, ids) + (self.n - 1) / 2.0
        if self.persp:
            depth = np.linalg.norm(centres - self.view.eye, axis=1)
        else:
            depth = centres @ self.view.view_dir
        return ids[np.argsort(depth, kind="stable")]

    def rays(self, starts: np.ndarray, size: tuple[int, int], ref: np.ndarray):
        """Rays through the window pixels, relative to a per-subcube point ``ref`` (B, 3).

        Returns float32 origins and directions, broadcastable to (B, S_r, S_c, 3).  Working
        relative to each subcube keeps float32 exact enough for any volume size.
        """
        S_r, S_c = size
        jc = np.arange(S_c, dtype=np.float32)[None, None, :, None]
        jr = np.arange(S_r, dtype=np.float32)[None, :, None, None]
        if self.persp:
            K = self.view.pixel_to_ray
            base = (starts[:, 0, None] + 0.5) * K[:, 0] + (starts[:, 1, None] + 0.5) * K[:, 1]
            base = (base + K[:, 2]).astype(np.float32)[:, None, None, :]
            dirs = base + jc * K[:, 0].astype(np.float32) + jr * K[:, 1].astype(np.float32)
            dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
            eye = (self.view.eye[None, :] - ref).astype(np.float32)[:, None, None, :]
            return eye, dirs
        M = self.view.pixel_to_index
        base = (starts[:, 0, None] + 0.5) * M[:3, 0] + (starts[:, 1, None] + 0.5) * M[:3, 1]
        base = (base + M[:3, 3] - ref).astype(np.float32)[:, None, None, :]
        org = base + jc * M[:3, 0].astype(np.float32) + jr * M[:3, 1].astype(np.float32)
        return org, M[:3, 2].astype(np.float32)[None, None, None, :]
