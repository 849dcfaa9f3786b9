"""Perspective shear-warp: layer compositing on a base plane for pinhole cameras.

The pinhole counterpart of :mod:`core.render.shear_warp` (Lacroute & Levoy's perspective
factorization, carried into the frequency domain):

1. **Base plane.**  ``a`` is the layers' axis (:func:`layer_axis`: the one most parallel
   to the view among those along which the eye lies outside the volume's support
   ``[-1, N_a]``, so every ray crosses the planes ``i_a = const`` in one order; an eye
   inside the volume has none, and :func:`core.render.pipeline.render` splits the view instead,
   :mod:`core.render.perspective_split`, as it does for an eye next to the volume) and
   ``z0`` the volume's near voxel face along ``a``.  Every point ``p`` projects through
   the eye ``e`` onto the plane ``i_a = z0``; a plane ``i_a = z`` of voxels lands there *scaled* by
   ``sigma(z) = (z0 - e_a) / (z - e_a)`` about the eye's foot.  So the projection of a
   subcube's own voxel plane ``x`` is exactly its 2-D band-limited interpolant, scaled by
   ``sigma`` and shifted: in the frequency domain, the plane's 2-D spectrum (one inverse
   DFT of the stored 3-D spectrum along ``a``) evaluated at ``k = w sigma / h`` through two
   Dirichlet factors (one small matrix product per axis and plane, shared by the layer's
   subcubes) times a per-subcube, per-plane shift phase.  Summed over the planes of each
   depth slab, then one inverse 2-D DFT as two matrix products.  No parallel-ray
   approximation is made: each voxel plane lands where the camera sees it.
2. **Line integrals.**  The planes are one voxel apart along ``a``; the ray through base
   pixel ``B`` crosses them ``|B - e| / |B_a - e_a|`` voxels apart, the factor that turns the
   sum over planes into the line integral (per base pixel).  Two kernels
   (:data:`KERNELS`): ``bilinear`` resamples each voxel plane bilinearly where the rays
   cross it (``sinc^2`` along ``b`` and ``c`` on each plane's spectrum; classic shear-warp's
   sampling), ``tent`` (the trilinear interpolant, what the ray caster integrates) also
   weights each subcube's summed slab by ``sinc^2`` of its central ray's shear along ``a``.
   With ``bilinear`` nothing per subcube follows the sum over a slab's planes, and the
   subcubes of one row of a layer share their row phase (the base position of their voxel
   rows depends on the row coordinate alone), so per slab and row one matrix takes the
   column-transformed planes straight to image rows (:meth:`_Projector._rows_by_group`).
3. **Composite** the layers front to back on the base plane (:mod:`core.render.layers`; the rays
   ``p(t) = e + t (B - e)`` cross plane ``i_a = z`` at ``t = (z - e_a) / (z0 - e_a)``) and
   **warp** once to the image: each output pixel's ray meets the base plane at one point
   (a 2-D projective map), sampled with Keys cubic weights, or bilinear ones where the
   image is magnified (:func:`core.render.shear_warp.resample_base`,
   :func:`core.render.shear_warp.warp_kernel_is_cubic`).  Depth is the distance from the eye.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import codec
from ..codec import blocks
from ..errors import CvrSettingsError
from . import composite, layers, lod
from .fourier_projection import (
    _column_matrix,
    _dirichlet,
    _plane_spectra_rows,
    _row_matrix,
    plane_idft_rows,
)
from .perspective import PerspectiveView
from .shear_warp import CAPPED_BASE_PIXELS, MAX_BASE_PIXELS, MAX_Q_PER_VOXEL, resample_base
from .transfer import TransferFunction

__all__ = [
    "PerspectiveFrame",
    "depth_ratio",
    "layer_axis",
    "perspective_frame",
    "render_perspective",
]


def layer_axis(view: PerspectiveView, shape: tuple[int, int, int]) -> int | None:
    """The layers' index axis for this eye (module docstring), or ``None`` if the eye is
    inside the volume's support along every axis."""
    centre = (np.asarray(shape, np.float64) - 1) / 2.0
    d = centre - np.asarray(view.eye, np.float64)
    best, score = None, -1.0
    for ax in range(3):
        if -1.0 <= view.eye[ax] <= shape[ax]:
            continue  # the planes i_a = const would be crossed in both orders
        if abs(d[ax]) > score:
            best, score = ax, abs(d[ax])
    return best


def depth_ratio(view: PerspectiveView, shape: tuple[int, int, int]) -> float:
    """How many times farther from the eye the volume's far voxel face is than its near
    one, along :func:`layer_axis` (``inf`` without a layer axis).  One base plane serves
    both: its planes near the eye are this many times magnified against the far ones, and
    so are their projection windows."""
    a = layer_axis(view, shape)
    if a is None:
        return float("inf")
    e_a = float(view.eye[a])
    near, far = (-0.5, shape[a] - 0.5) if e_a < 0 else (shape[a] - 0.5, -0.5)
    return (far - e_a) / (near - e_a)


@dataclass
class PerspectiveFrame:
    """The base plane of a pinhole view (module docstring).

    ``axis`` a, ``rows_axis`` b and ``cols_axis`` c (index axes); the plane ``i_a = z0``;
    base pixel ``(j_c, j_r)`` has its centre at ``(c, b) = lo + (j + 1/2) h``; ``shape`` is
    (rows, cols); ``forward`` is +1 when the rays run towards +a.
    """

    eye: np.ndarray
    axis: int
    rows_axis: int
    cols_axis: int
    z0: float
    h: float
    lo: np.ndarray
    shape: tuple[int, int]
    forward: int
    capped: bool = False  # max_spacing made the plane finer than the pixels: the warp averages

    def to_plane(self, p: np.ndarray) -> np.ndarray:
        """Index points (..., 3) -> (c, b) where their ray from the eye meets the plane."""
        e = self.eye
        a, b, c = self.axis, self.rows_axis, self.cols_axis
        s = (self.z0 - e[a]) / (p[..., a] - e[a])
        return np.stack([e[c] + (p[..., c] - e[c]) * s, e[b] + (p[..., b] - e[b]) * s], axis=-1)

    def pixel_points(self) -> np.ndarray:
        """Index-space centres of all base pixels, (Hb, Wb, 3)."""
        Hb, Wb = self.shape
        P = np.empty((Hb, Wb, 3))
        P[..., self.axis] = self.z0
        P[..., self.cols_axis] = self.lo[0] + (np.arange(Wb) + 0.5)[None, :] * self.h
        P[..., self.rows_axis] = self.lo[1] + (np.arange(Hb) + 0.5)[:, None] * self.h
        return P


def perspective_frame(
    view: PerspectiveView,
    shape: tuple[int, int, int],
    spacing_factor: float = 1.0,
    margin: int = 4,
    min_spacing: float = 0.0,
    max_spacing: float = np.inf,
    *,
    axis: int | None = None,
    z_range: tuple[float, float] | None = None,
    pixel_mask: np.ndarray | None = None,
) -> PerspectiveFrame | None:
    """Choose the base plane, its spacing and extent; ``None`` if no layer axis exists or
    the image does not meet the volume.

    By default the layers run along :func:`layer_axis` through the whole volume.  With
    ``axis`` and ``z_range = (z_near, z_far)`` (half-integer plane coordinates along
    ``axis``, the eye on the near side of ``z_near``) only that slice of the volume is
    rendered, its base plane at ``z_near``; with ``pixel_mask`` (H, W) only those output
    pixels are served (:mod:`core.render.perspective_split`).

    The spacing is ``spacing_factor`` times the smallest extent of an output pixel on the
    base plane, over the output pixels whose rays meet the volume (at most
    :data:`~core.render.shear_warp.MAX_Q_PER_VOXEL` base pixels per voxel of the near face), and at
    least ``min_spacing`` voxels of the far face (planes shrink with distance from the eye,
    so no voxel plane is sampled coarser than ``min_spacing`` of its own voxels; see
    :func:`core.render.shear_warp.base_frame`), and at most ``max_spacing`` far-face voxels (no
    plane sampled coarser than ``max_spacing`` of its own voxels).
    """
    e = np.asarray(view.eye, np.float64)
    planes = _layer_planes(view, shape, e, axis, z_range)
    if planes is None:
        return None
    a, z0, far, forward = planes
    b, c = (x for x in range(3) if x != a)
    fr = PerspectiveFrame(e, a, b, c, z0, 1.0, np.zeros(2), (1, 1), forward)
    # the volume's footprint: its voxel extent along a and support [-1, N] across
    box_lo = np.array([-1.0, -1.0, -1.0])
    box_hi = np.asarray(shape, np.float64).copy()
    box_lo[a], box_hi[a] = min(z0, far), max(z0, far)
    corners = np.array(np.meshgrid(*zip(box_lo, box_hi, strict=True), indexing="ij"))
    vol = fr.to_plane(corners.reshape(3, -1).T)
    v_lo, v_hi = vol.min(axis=0), vol.max(axis=0)
    hit = _PlaneHits(e, view.pixel_to_ray, a, b, c, z0)
    centre = (np.asarray(shape, np.float64) - 1) / 2.0
    smin = _pixel_extent(view, hit, corners, centre, v_lo, v_hi, pixel_mask)
    if smin is None:
        return None  # no output pixel's ray meets the volume
    sigma_far = (z0 - e[a]) / (far - e[a])  # base-plane length of one far-face voxel
    h_free = max(spacing_factor * smin, min_spacing * sigma_far, 1.0 / MAX_Q_PER_VOXEL)
    capped = h_free > max_spacing * sigma_far
    h = max(min(h_free, max_spacing * sigma_far), 1.0 / MAX_Q_PER_VOXEL)
    bounds = _served_footprint(view, hit, v_lo, v_hi, pixel_mask)
    if bounds is None:
        return None
    lo0, hi0 = bounds
    # Put a base pixel centre where the ray of the output pixel nearest the volume's
    # centre meets the plane: near the axis the warp then samples base pixel centres.
    ctr = view.project(centre[None])[0]
    x_ref = np.clip(np.floor(ctr[0]) + 0.5, 0.5, view.width - 0.5)
    y_ref = np.clip(np.floor(ctr[1]) + 0.5, 0.5, view.height - 0.5)
    p_ref, ok_ref = hit(np.array([x_ref]), np.array([y_ref]))
    p_snap = p_ref[0] if ok_ref[0] else None
    fit = _fit_perspective_base(lo0, hi0, p_snap, h, h_free, margin, capped)
    if fit is None:
        return None
    lo, W, H, h = fit
    capped = capped and h < h_free
    if W * H > MAX_BASE_PIXELS:
        raise CvrSettingsError(
            f"the base-plane image would be {W}x{H} pixels (limit {MAX_BASE_PIXELS}); "
            "use a coarser output pixel or render in tiles"
        )
    return PerspectiveFrame(e, a, b, c, z0, h, lo, (H, W), forward, capped)


def _layer_planes(
    view: PerspectiveView,
    shape: tuple[int, int, int],
    e: np.ndarray,
    axis: int | None,
    z_range: tuple[float, float] | None,
) -> tuple[int, float, float, int] | None:
    """Layer axis ``a``, base plane ``z0``, far plane (index coordinates along ``a``) and
    ``forward`` (+1 when the rays run towards +a); None when no layer axis exists."""
    if axis is None:
        a = layer_axis(view, shape)
        if a is None:
            return None
        forward = 1 if e[a] < 0 else -1
        z0 = -0.5 if forward > 0 else shape[a] - 0.5
        far = shape[a] - 0.5 if forward > 0 else -0.5
    else:
        a = int(axis)
        z0, far = (float(z) for z in z_range)
        forward = 1 if far > z0 else -1
        if not (z0 - e[a]) * forward > 0:
            raise CvrSettingsError("the eye must lie on the near side of the base plane")
    return a, z0, far, forward


@dataclass(frozen=True, eq=False)
class _PlaneHits:
    """Where the rays of output pixel points meet the base plane ``i_a = z0``."""

    e: np.ndarray  # eye, index space (3,)
    K: np.ndarray  # pixel -> ray direction (3, 3)
    a: int
    b: int
    c: int
    z0: float

    def __call__(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plane points (c, b), shape x.shape + (2,), and whether the ray meets it in front."""
        e, a, b, c = self.e, self.a, self.b, self.c
        d = np.stack([x, y, np.ones_like(x)], -1) @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (self.z0 - e[a]) / d[..., a]
        ok = s > 0
        pt = e[[c, b]] + d[..., [c, b]] * s[..., None]
        return pt, ok


def _pixel_extent(
    view: PerspectiveView,
    hit: _PlaneHits,
    corners: np.ndarray,
    centre: np.ndarray,
    v_lo: np.ndarray,
    v_hi: np.ndarray,
    pixel_mask: np.ndarray | None,
) -> float | None:
    """Smallest extent (plane voxels) of an output pixel on the base plane over sample pixels
    whose rays meet the volume's footprint ``[v_lo, v_hi]``; None if none does."""
    # output pixels' rays on the plane, for the spacing: a 17 x 17 grid of sample pixels, the
    # pixel nearest the volume's centre and those of its box corners (a volume small in the
    # image may fall between grid points)
    if pixel_mask is None:
        gx = np.linspace(0.5, view.width - 0.5, 17)
        gy = np.linspace(0.5, view.height - 0.5, 17)
        X, Y = (g.ravel() for g in np.meshgrid(gx, gy))
    else:  # the served pixels (all bound the plane, below); 1024 of those that see the
        mr, mc = np.nonzero(pixel_mask)  # volume (and the volume's own pixels, added
        X, Y = mc + 0.5, mr + 0.5  # next) set the spacing and whether the plane is needed
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = view.project(np.vstack([centre, corners.reshape(3, -1).T]))
    pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > 0)]
    X = np.r_[X, np.clip(np.floor(pts[:, 0]) + 0.5, 0.5, view.width - 0.5)]
    Y = np.r_[Y, np.clip(np.floor(pts[:, 1]) + 0.5, 0.5, view.height - 0.5)]
    eps = 0.5
    p0, ok0 = hit(X, Y)
    inside = ok0 & np.all((p0 >= v_lo) & (p0 <= v_hi), axis=-1)
    if pixel_mask is not None and np.count_nonzero(inside) > 1024:
        keep = np.flatnonzero(inside)
        X, Y, p0, ok0 = (x[keep[:: keep.size // 1024]] for x in (X, Y, p0, ok0))
        inside = np.ones(X.shape, bool)
    px, okx = hit(X + eps, Y)
    py, oky = hit(X, Y + eps)
    inside &= okx & oky
    if not inside.any():
        return None
    J = np.stack([(px - p0) / eps, (py - p0) / eps], axis=-1)[inside]  # (N, 2, 2)
    return float(np.linalg.svd(J, compute_uv=False).min())


def _served_footprint(
    view: PerspectiveView,
    hit: _PlaneHits,
    v_lo: np.ndarray,
    v_hi: np.ndarray,
    pixel_mask: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The volume's footprint on the plane cut to the served pixels' (c, b); None if no
    served pixel's ray meets the plane."""
    # the image's footprint, when every corner ray meets the plane in front of the eye
    cx = np.array([0.0, view.width, 0.0, view.width])
    cy = np.array([0.0, 0.0, view.height, view.height])
    pc, okc = hit(cx, cy)
    lo0, hi0 = v_lo.copy(), v_hi.copy()
    if pixel_mask is not None:  # the served pixels' footprints: their corners' rays
        mr, mc = np.nonzero(pixel_mask)
        pm = [hit(mc + dx, mr + dy) for dx in (0.0, 1.0) for dy in (0.0, 1.0)]
        okm = np.all([ok for _, ok in pm], axis=0)
        if not okm.any():
            return None
        pts_m = np.concatenate([p[okm] for p, _ in pm])
        lo0 = np.maximum(lo0, pts_m.min(axis=0))
        hi0 = np.minimum(hi0, pts_m.max(axis=0))
    elif okc.all():
        lo0 = np.maximum(lo0, pc.min(axis=0))
        hi0 = np.minimum(hi0, pc.max(axis=0))
    return lo0, hi0


def _fit_perspective_base(
    lo0: np.ndarray,
    hi0: np.ndarray,
    p_ref: np.ndarray | None,
    h: float,
    h_free: float,
    margin: int,
    capped: bool,
) -> tuple[np.ndarray, int, int, float] | None:
    """First corner ``lo`` (c, b), width, height and final spacing ``h`` of the base image
    (a base pixel centre on ``p_ref`` when given); None when the footprint is empty."""
    while True:
        lo, hi = lo0 - margin * h, hi0 + margin * h
        if np.any(hi <= lo):
            return None
        if p_ref is not None:
            lo = p_ref - h * (np.ceil((p_ref - lo) / h - 0.5) + 0.5)
        W, H = (int(np.ceil((hi[i] - lo[i]) / h)) for i in range(2))
        # as core.render.shear_warp.base_frame: a capped plane stays within CAPPED_BASE_PIXELS
        if not capped or W * H <= CAPPED_BASE_PIXELS or h >= h_free:
            return lo, W, H, h
        h = min(h_free, h * max(1.05, np.sqrt(W * H / CAPPED_BASE_PIXELS)))


@dataclass
class _Windows:
    """What :mod:`core.render.layers` asks of a plan: window size, the slabs' own-voxel ranges."""

    size: tuple[int, int]
    ranges: list[tuple[int, int]]

    def slab_ranges(self) -> list[tuple[int, int]]:
        return self.ranges


KERNELS = ("tent", "bilinear")


def check_kernel(kernel: str) -> None:
    """Refuse a slice kernel outside :data:`KERNELS`, naming the allowed ones."""
    if kernel not in KERNELS:
        raise CvrSettingsError(f"kernel must be one of {KERNELS}, got {kernel!r}")


# How far past the voxel centres a plane's projection reaches, in voxels (the window
# margin's floor): the tent's sinc^2 along ``a`` spreads it by half a voxel more than the
# bilinear resampling of each plane (core.render.shear_warp.WINDOW_REACH).
WINDOW_REACH = {"tent": 1.5, "bilinear": 1.0}

# The bilinear rows go by layer row (_Projector._rows_by_group: one small product per row
# and slab) when the rows hold at least this many subcubes on average, else subcube by
# subcube (one product per plane for the whole batch): a row of one subcube is cheaper alone.
ROW_GROUP_MIN = 2


def _phases(phi: np.ndarray, S: int, o: int, half: bool) -> np.ndarray:
    """``exp(-2 pi i phi w)`` for the frequencies ``w`` (cycles per pixel) of a window of
    ``S`` pixels sampled ``o`` times finer: ``rfftfreq(o S) o`` with ``half``, else
    ``fftfreq(o S) o``; complex64 ``phi.shape + (len(w),)``.

    Powers of ``exp(-2 pi i phi / S)`` by a running product in complex128 (one exponential
    per offset instead of one per frequency), negative frequencies their conjugates."""
    N = o * S
    K = N // 2 + 1
    z = np.exp(-2j * np.pi * np.asarray(phi, np.float64) / S)
    pw = np.empty(z.shape + (K,), np.complex128)
    pw[..., 0] = 1.0
    if K > 1:
        pw[..., 1:] = z[..., None]
        np.cumprod(pw[..., 1:], axis=-1, out=pw[..., 1:])
    pw = pw.astype(np.complex64)
    if half:
        return pw
    # fftfreq order: 0 .. (N - 1) // 2, then -(N // 2) .. -1
    return np.concatenate([pw[..., : (N + 1) // 2], np.conj(pw[..., N // 2 : 0 : -1])], axis=-1)


class _Projector:
    """Projections of one view's subcubes onto the base plane (module docstring, item 1)."""

    def __init__(
        self,
        frame: PerspectiveFrame,
        cv,
        own: np.ndarray,
        slabs: int,
        margin: int,
        oversample: int = 1,
        z_range: tuple[float, float] | None = None,
        first_plane_half: bool = False,
        kernel: str = "tent",
    ):
        check_kernel(kernel)
        self.fr = frame
        self.o = int(oversample)
        self.kernel = kernel
        n, ov = cv.settings.block, cv.settings.overlap
        self.n, self.ov, self.m = n, ov, cv.m
        self.own = own
        e, a = frame.eye, frame.axis
        edges = np.linspace(0, n, slabs + 1).round().astype(int)
        ranges = [(int(p), int(q)) for p, q in zip(edges[:-1], edges[1:], strict=True) if q > p]
        self.ranges = ranges if frame.forward > 0 else ranges[::-1]
        # per subcube and own plane x: scale and the (col, row) base position of voxel y = 0
        z = own[:, a, None] + np.arange(n)[None, :]  # (B, n)
        # planes outside z_range weigh nothing; their scale is that of the nearest one in it
        self.plane_w = None
        if z_range is not None:
            z_lo, z_hi = sorted(z_range)
            inside = (z > z_lo) & (z < z_hi)
            w = inside.astype(np.float32)
            if first_plane_half:  # the plane next to the near face: half of it is in front
                w[z == z_range[0] + 0.5 * frame.forward] *= np.float32(0.5)
            if not np.all(w == 1):
                self.plane_w = w
            z = np.clip(z, np.ceil(z_lo), np.floor(z_hi))
        self.sigma = (frame.z0 - e[a]) / (z - e[a])
        bc = np.stack([own[:, frame.cols_axis], own[:, frame.rows_axis]], axis=-1)  # (B, 2)
        e_bc = np.array([e[frame.cols_axis], e[frame.rows_axis]])
        pos = e_bc + (bc[:, None, :] - e_bc) * self.sigma[..., None]  # (B, n, 2) plane coords
        self.origin = (pos - frame.lo) / frame.h  # continuous base pixels (centre j + 1/2)
        ext = (n - 1) * self.sigma / frame.h  # footprint of a plane, pixels
        lo = self.origin.min(axis=1)
        hi = (self.origin + ext[..., None]).max(axis=1)
        reach = WINDOW_REACH[kernel]
        self.margin = max(2, margin, int(np.ceil(reach * self.sigma.max() / frame.h)) + 1)
        self.starts = np.floor(lo - self.margin).astype(np.int64)  # (B, 2: col, row)
        span = np.ceil(hi - self.starts + self.margin).astype(int).max(axis=0) + 1
        S_c, S_r = (int(s) | 1 for s in span)
        self.size = (S_r, S_c)
        self.EaT = plane_idft_rows(self.m, ov, n)  # (x s/t, u_a)
        o = self.o  # the slice spans o times the band; the image is decimated by o
        self.w_c = np.fft.rfftfreq(o * S_c) * o
        self.w_r = np.fft.fftfreq(o * S_r) * o
        self.row_T = np.ascontiguousarray(_row_matrix(S_r, o).T)  # (y_r, w_r)
        self.col_int = _column_matrix(S_c, o)  # (2 w_c, y_c)
        self._ops: dict = {}
        # central ray of each subcube, for the tent's sinc^2 along a
        centre = own + (n - 1) / 2.0
        self.dirs = centre - e

    def windows(self) -> _Windows:
        return _Windows(self.size, self.ranges)

    def _layer_ops(self, sig: np.ndarray):
        """Per-plane Dirichlet matrices of one layer (planes with scales ``sig`` (n,)):
        columns (x, u_c, w_c) and rows transposed (x, w_r, u_r), complex64, each with the
        plane's in-plane ``sinc^2`` (both kernels resample a plane bilinearly)."""
        key = tuple(np.round(sig, 12))
        if key not in self._ops:
            m, ov, n, h = self.m, self.ov, self.n, self.fr.h
            s = np.asarray(sig, np.float64)[:, None]
            out = []
            for w in (self.w_c, self.w_r):
                k = w[None, :] * s / h  # (x, w)
                # the sums are mass per base pixel; a base pixel is h / s voxels wide on
                # this plane, so (s / h)^2 turns them into the plane's density
                wgt = np.sinc(k) ** 2 * (s / h)
                D = _dirichlet(k.ravel(), m, ov, ov, n).reshape(n, len(w), m) * wgt[..., None]
                out.append(D.astype(np.complex64))
            self._ops[key] = (np.ascontiguousarray(out[0].transpose(0, 2, 1)), out[1])
        return self._ops[key]

    def __call__(self, idx: np.ndarray, spec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projection images (B, slabs, S_r, S_c) float32 of one layer's subcubes ``idx``
        (stored DHT spectra ``spec`` (B, m, m, m)) and their windows' starts (B, 2), in the
        order of ``idx`` (or, for the bilinear kernel, that order sorted by the subcubes'
        row coordinate, which :func:`render_perspective` already gives).

        Layouts chosen so that each step is one matrix product on contiguous data: plane
        spectra (x, u_r, b, u_c) (:func:`core.render.fourier_projection._plane_spectra_rows`) ->
        column factor (x, u_r, b, w_c) and phase -> the rows -> (slab, y_r, b, w_c) ->
        column inverse DFT (slab, y_r, b, y_c); a transposed view of that is returned.
        The rows: with the tent, the row factor (x, w_r, b, w_c), each subcube's phase,
        the slab sums, the tent's weights and the row inverse DFT
        (:meth:`_rows_per_subcube`); with the bilinear kernel (no per-subcube weights after
        the sum) :meth:`_rows_by_group`, unless the layer's rows hold fewer than
        :data:`ROW_GROUP_MIN` subcubes on average.
        """
        fr = self.fr
        a, b, c = fr.axis, fr.rows_axis, fr.cols_axis
        bilinear = self.kernel == "bilinear"
        if bilinear:
            key = self.own[idx, b]
            if np.any(np.diff(key) < 0):  # rows grouped: sort them (one copy)
                perm = np.argsort(key, kind="stable")
                idx, spec, key = idx[perm], spec[perm], key[perm]
            cuts = np.r_[0, np.flatnonzero(np.diff(key)) + 1, len(idx)]
        B, m, n, o = spec.shape[0], self.m, self.n, self.o
        S_r, S_c = self.size
        Sc2 = len(self.w_c)
        Dcx, DrxT = self._layer_ops(self.sigma[idx[0]])  # one layer: the same planes
        R1 = _plane_spectra_rows(spec, (a, b, c), self.EaT)  # (x, u_r, b, u_c)
        R2 = np.matmul(R1.reshape(n, m * B, m), Dcx).reshape(n, m, B, Sc2)
        # per subcube and plane: where voxel y = 0 lands relative to the window's first
        # sample centre (start + 1/2), a phase in each direction
        phi = self.origin[idx] - (self.starts[idx, None, :] + 0.5)  # (B, n, 2)
        ph_c = _phases(phi[..., 0].T, S_c, o, half=True)  # (x, b, w_c)
        R2 *= ph_c[:, None]
        if bilinear and B >= ROW_GROUP_MIN * (len(cuts) - 1):
            Y = self._rows_by_group(idx, R2, DrxT, phi, cuts)
        else:
            Y = self._rows_per_subcube(idx, R2, DrxT, phi, tent=not bilinear)
        img = Y.view(np.float32).reshape(-1, 2 * Sc2) @ self.col_int
        img = img.reshape(len(self.ranges), S_r, B, S_c)
        return img.transpose(2, 0, 1, 3), self.starts[idx]

    def _rows_per_subcube(self, idx, R2, DrxT, phi, tent: bool) -> np.ndarray:
        """Rows of :meth:`__call__` subcube by subcube (the tent, whose weights follow the
        slab sums; the bilinear kernel where the layer's rows hold few subcubes):
        (slab, y_r, b * w_c) complex64."""
        fr = self.fr
        a, b, c = fr.axis, fr.rows_axis, fr.cols_axis
        n, m, B, Sc2 = R2.shape
        S_r = self.size[0]
        Sr_o = len(self.w_r)
        # one product per plane with the layer's shared row matrix (BLAS over all the
        # layer's subcubes), then each subcube's row phase and plane weight
        T = np.matmul(DrxT, R2.reshape(n, m, B * Sc2)).reshape(n, Sr_o, B, Sc2)
        ph_r = _phases(phi[..., 1].T, S_r, self.o, half=False).transpose(0, 2, 1)
        if self.plane_w is not None:
            ph_r = ph_r * self.plane_w[idx].T[:, None, :]
        T *= ph_r[..., None]  # (x, w_r, b, 1)
        G = np.empty((len(self.ranges), Sr_o, B, Sc2), np.complex64)
        for j, (lo, hi) in enumerate(self.ranges):
            np.sum(T[lo:hi], axis=0, out=G[j])
        if tent:
            # the tent along a: sinc^2 of the slice's a-frequency for the subcube's central
            # ray, (w_r, b, w_c)
            d = self.dirs[idx]
            g = self.sigma[idx, n // 2] / (fr.h * d[:, a])  # (b,)
            f32 = np.float32
            ka = -(
                self.w_r.astype(f32)[:, None, None] * (d[:, b] * g).astype(f32)[None, :, None]
                + self.w_c.astype(f32)[None, None, :] * (d[:, c] * g).astype(f32)[None, :, None]
            )
            G *= np.sinc(ka) ** 2
        return np.matmul(self.row_T, G.reshape(len(self.ranges), Sr_o, B * Sc2))

    def _rows_by_group(self, idx, R2, DrxT, phi, cuts) -> np.ndarray:
        """Rows of :meth:`__call__` for the bilinear kernel: (slab, y_r, b * w_c) complex64.

        A subcube's row phase depends only on its row coordinate and the plane (the base
        position of its voxel row 0 and its window's first row), so the subcubes of one
        row of the layer (``cuts``: the runs of ``idx``) share it: per slab and row, the
        planes' row factors, their phases and plane weights and the row inverse DFT are one
        matrix ((x, u_r) -> y_r), met by the row's columns of the column-transformed
        planes -- the row spectrum is never formed (as in
        :func:`core.render.fourier_projection._project_fused`)."""
        n, m, B, Sc2 = R2.shape
        S_r = self.size[0]
        Sr_o = len(self.w_r)
        first = cuts[:-1]
        ph = _phases(phi[first, :, 1], S_r, self.o, half=False)  # (G, x, w_r)
        M = DrxT[None] * ph[..., None]  # (G, x, w_r, u_r)
        if self.plane_w is not None:
            M *= self.plane_w[idx[first]][:, :, None, None]
        Y = np.empty((len(self.ranges), S_r, B * Sc2), np.complex64)
        for j, (lo, hi) in enumerate(self.ranges):
            Mj = M[:, lo:hi].transpose(0, 2, 1, 3).reshape(len(first), Sr_o, (hi - lo) * m)
            K = np.matmul(self.row_T, Mj)  # (G, y_r, (x, u_r))
            R = R2[lo:hi].reshape((hi - lo) * m, B * Sc2)
            for g, (b0, b1) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
                Y[j, :, b0 * Sc2 : b1 * Sc2] = K[g] @ R[:, b0 * Sc2 : b1 * Sc2]
        return Y


def _t_range(
    fr: PerspectiveFrame, z_range: tuple[float, float], first_plane_half: bool
) -> tuple[float, float]:
    """The rays' parameter range ``(t_lo, t_hi)`` within the planes ``z_range`` (from the
    first plane itself with ``first_plane_half``): ``p_a = e_a + t (z0 - e_a)``, the same
    ``t`` for every ray of the frame."""
    z_near = z_range[0] + (0.5 * fr.forward if first_plane_half else 0.0)
    t_a = [(z - fr.eye[fr.axis]) / (fr.z0 - fr.eye[fr.axis]) for z in (z_near, z_range[1])]
    return max(0.0, min(t_a)), max(t_a)


def _base_rays(fr: PerspectiveFrame, shape):
    """Per base pixel: support interval across ``a`` (``t >= 0``), ``|dir|`` and the factor
    ``|dir| / |dir_a|`` (float32 (Hb, Wb)); rays ``e + t dir``, ``dir = B - e``."""
    dirs = fr.pixel_points() - fr.eye
    lo_t = np.zeros(fr.shape)
    hi_t = np.full(fr.shape, np.inf)
    for ax in (fr.rows_axis, fr.cols_axis):
        o, da = fr.eye[ax], dirs[..., ax]
        flat = da == 0
        inside = -1.0 < o < shape[ax]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = np.where(flat, -np.inf if inside else np.inf, (-1.0 - o) / da)
            t2 = np.where(flat, np.inf if inside else -np.inf, (shape[ax] - o) / da)
        np.maximum(lo_t, np.minimum(t1, t2), out=lo_t)
        np.minimum(hi_t, np.maximum(t1, t2), out=hi_t)
    step = np.linalg.norm(dirs, axis=-1)
    factor = step / abs(fr.z0 - fr.eye[fr.axis])
    f32 = np.float32
    return lo_t.astype(f32), hi_t.astype(f32), step.astype(f32), factor.astype(f32)


def _empty_image(H: int, W: int, C: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(rgb, alpha, depth)`` of a view that sees nothing."""
    z = np.zeros((H, W), np.float32)
    return np.zeros((H, W, C), np.float32), z, np.full_like(z, np.inf)


def _sees_nothing(
    view: PerspectiveView, tf: TransferFunction, stats: dict, **update: object
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Record ``update`` in ``stats`` and return the empty image of ``view``."""
    stats.update(update)
    return _empty_image(view.height, view.width, 1 if tf.is_grey else 3)


def render_perspective(
    cv: codec.CompressedVolume,
    view: PerspectiveView,
    tf: TransferFunction,
    settings: layers.LayerSettings,
    *,
    progress: Callable[[float, str], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    stats: dict | None = None,
    axis: int | None = None,
    z_range: tuple[float, float] | None = None,
    pixel_mask: np.ndarray | None = None,
    first_plane_half: bool = False,
    part: tuple[int, int] | None = None,
    partial: layers.Accumulators | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | layers.Accumulators | None:
    """Render a pinhole view by perspective shear-warp (module docstring).

    Returns ``(rgb, alpha, depth)`` like :func:`core.render.shear_warp.render_layers` (``depth``:
    the distance from the eye, ``inf`` where nothing is seen), or ``None`` when the eye is
    inside the volume along every axis.  ``axis``, ``z_range`` (half-integer plane
    coordinates ``(near, far)`` along ``axis``, index space) and ``pixel_mask`` (bool (H, W))
    render only those planes for the masked pixels, the others left empty
    (:func:`perspective_frame`); ``first_plane_half`` counts the plane next to the near end
    at half weight and starts the rays there (its other half belongs to what lies in front,
    :mod:`core.render.perspective_split`).  ``settings.kernel`` (:data:`KERNELS`, module
    docstring item 2): ``tent`` integrates the trilinear interpolant along each subcube's
    central ray, ``bilinear`` samples each voxel plane's bilinear interpolant; X-ray keeps
    the tent.  ``settings.lod_ratio`` and ``max_level`` are not used.  ``part`` and
    ``partial``: as in :func:`core.render.shear_warp.render_layers` (a part that sees
    nothing returns None).
    """
    s = settings
    check_kernel(s.kernel)
    n = cv.settings.block
    if stats is None:
        stats = defaultdict(float)
    xray = tf.kind == "xray"
    slabs = 1 if xray else min(s.slabs, n)
    a = layer_axis(view, cv.shape) if axis is None else int(axis)
    if a is None:
        return None
    frame = perspective_frame(
        view, cv.shape, s.spacing_factor, margin=max(2, s.margin) + 1,
        min_spacing=s.min_spacing, max_spacing=s.max_spacing, axis=axis, z_range=z_range,
        pixel_mask=pixel_mask,
    )  # fmt: skip
    kernel = "tent" if xray else s.kernel
    stats.update(compositing="layers", scheme="exact", plans=1, layer_axis=a, kernel=kernel)
    if frame is None and part is not None:
        return None
    if frame is None:
        return _sees_nothing(view, tf, stats, window=[0, 0], base=[0, 0], spacing=None)
    t0 = time.perf_counter()
    ids, own = _layer_subcubes(cv, frame, s.skip_empty, z_range)
    proj_args = (slabs, s.margin, s.oversample, z_range, first_plane_half, kernel)
    ids, own, proj = _visible_subcubes(frame, cv, ids, own, proj_args, s.skip_offscreen, stats)
    if proj is None and part is not None:
        return None
    if proj is None:  # nothing stored (in these planes) or every subcube off the plane
        return _sees_nothing(
            view, tf, stats, window=[0, 0], base=list(frame.shape), spacing=frame.h
        )
    setup = _perspective_setup(frame, proj, ids, own, cv, xray, z_range, first_plane_half)
    stats.update(window=list(proj.size), base=list(frame.shape), spacing=frame.h)
    stats["t_project"] += time.perf_counter() - t0
    acc = layers.composite_part(
        lod.stored_blocks(cv), tf, setup, s, stats, progress, cancel, part, partial
    )
    if part is not None:
        return acc
    t2 = time.perf_counter()
    out = _warp_perspective(view, frame, tf, acc, setup.step_len, pixel_mask, s.threads)
    stats["t_composite"] += time.perf_counter() - t2
    return out


def _visible_subcubes(
    frame: PerspectiveFrame,
    cv: codec.CompressedVolume,
    ids: np.ndarray,
    own: np.ndarray,
    proj_args: tuple,
    skip_offscreen: bool,
    stats: dict,
) -> tuple[np.ndarray, np.ndarray, _Projector | None]:
    """``ids``, ``own`` without the subcubes off the plane (with ``skip_offscreen``) and the
    :class:`_Projector` of the rest (``proj_args``: its arguments after ``own``); None if
    none is left."""
    if len(ids) == 0:
        return ids, own, None
    proj = _Projector(frame, cv, own, *proj_args)
    if skip_offscreen:
        keep = _on_plane(proj, frame.shape, stats)
        ids, own = ids[keep], own[keep]
        proj = _Projector(frame, cv, own, *proj_args) if len(ids) else None
    return ids, own, proj


def _on_plane(proj: _Projector, shape: tuple[int, int], stats: dict) -> np.ndarray:
    """Indices of the subcubes whose window meets the base plane (rows, cols) ``shape``;
    counts the others in ``stats["offscreen"]``."""
    Hb, Wb = shape
    st = proj.starts
    S_r, S_c = proj.size
    on = (st[:, 0] < Wb) & (st[:, 0] + S_c > 0) & (st[:, 1] < Hb) & (st[:, 1] + S_r > 0)
    stats["offscreen"] = int(np.count_nonzero(~on))
    return np.flatnonzero(on)


def _perspective_setup(
    frame: PerspectiveFrame,
    proj: _Projector,
    ids: np.ndarray,
    own: np.ndarray,
    cv: codec.CompressedVolume,
    xray: bool,
    z_range: tuple[float, float] | None,
    first_plane_half: bool,
) -> layers.LayerSetup:
    """The layer loop's :class:`~core.render.layers.LayerSetup` on the perspective base plane."""
    a, n = frame.axis, cv.settings.block
    rank = (own[:, a] // n).astype(np.int64) * frame.forward
    lo_t, hi_t, step_len, factor = _base_rays(frame, cv.shape)
    t_range = None if z_range is None else _t_range(frame, z_range, first_plane_half)
    return layers.LayerSetup(
        ids=ids, own=own, starts=proj.starts, rank=rank, shape=frame.shape,
        windows=proj.windows(), project=proj, lo_t=None if xray else lo_t,
        hi_t=None if xray else hi_t, o_a=float(frame.eye[a]),
        inv_da=1.0 / (frame.z0 - frame.eye[a]), step_len=step_len, axis=a, sum_scale=factor,
        t_range=t_range, batch_last=True,  # _plane_spectra_rows
    )  # fmt: skip


def _layer_subcubes(
    cv: codec.CompressedVolume,
    frame: PerspectiveFrame,
    skip_empty: bool,
    z_range: tuple[float, float] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Subcube ids (B,) and own origins (B, 3; index space, float64) by layer, row, column,
    only those with an own plane inside ``z_range`` when given."""
    n, a = cv.settings.block, frame.axis
    ids = np.arange(cv.empty.size) if not skip_empty else np.asarray(cv.block_ids)
    own = blocks.block_origins(cv.grid, n, ids).astype(np.float64)
    # by layer, then row, then column: each layer's rows are runs (_Projector._rows_by_group)
    by_row = np.lexsort((own[:, frame.cols_axis], own[:, frame.rows_axis], own[:, a]))
    ids, own = ids[by_row], own[by_row]
    if z_range is not None:  # subcubes with an own plane inside the range
        z_lo, z_hi = sorted(z_range)
        keep = (own[:, a] + n - 1 > z_lo) & (own[:, a] < z_hi)
        ids, own = ids[keep], own[keep]
    return ids, own


def _warp_perspective(
    view: PerspectiveView,
    frame: PerspectiveFrame,
    tf: TransferFunction,
    acc: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    step_len: np.ndarray,
    pixel_mask: np.ndarray | None,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample the base-plane accumulators ``acc`` (rgb, alpha, depth numerator and weight
    of :func:`core.render.layers.composite_layers`) to the output pixels: ``(rgb (H, W, C),
    alpha, depth)``, ``k`` applied for X-ray; pixels outside ``pixel_mask`` are left empty;
    ``threads`` worker threads resample bands of rows."""
    acc_rgb, acc_a, dnum, dw = acc
    xray = tf.kind == "xray"
    base_depth = None
    if not xray:
        with np.errstate(divide="ignore", invalid="ignore"):
            base_depth = composite.mean_depth(dnum, dw, np.nan) * step_len
    a = frame.axis
    # each output pixel's ray meets the base plane at one point (a projective map)
    d = view.ray_directions()
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (frame.z0 - frame.eye[a]) / d[..., a]
        pc = frame.eye[frame.cols_axis] + s * d[..., frame.cols_axis]
        pr = frame.eye[frame.rows_axis] + s * d[..., frame.rows_axis]
        ok = s > 0 if pixel_mask is None else (s > 0) & pixel_mask  # others: not sampled
        u = np.where(ok, (pc - frame.lo[0]) / frame.h, np.nan)
        v = np.where(ok, (pr - frame.lo[1]) / frame.h, np.nan)
    rgb, alpha, depth = resample_base(
        acc_rgb, acc_a, base_depth, u, v, xray, minify=frame.capped, threads=threads
    )
    if pixel_mask is not None:
        rgb[~pixel_mask] = 0.0
        alpha[~pixel_mask] = 0.0
        depth[~pixel_mask] = np.inf
    if xray:
        rgb = rgb * np.float32(tf.k)
    return rgb, alpha, depth
