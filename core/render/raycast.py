"""Ground-truth spatial-domain ray caster (the reference for the compressed renderer).

Density model
-------------
The volume is the trilinear interpolant of the normalised density ``D`` with
zero outside the array: voxel ``a[i0, i1, i2]`` is a sample at ``(i0, i1, i2)``
and the interpolant is ``sum a[i] hat(x0 - i0) hat(x1 - i1) hat(x2 - i2)`` with
the unit hat function.  Its support is the box ``[-1, n]`` per axis and its
integral over space is exactly ``a.sum()`` (mass conservation).

Sampling
--------
Distance along a ray is index-space length ``s = t * |M[:3, 2]|`` (equal to the view's
``t`` for :func:`core.render.camera.orthographic_view`).  Samples are taken at ``s in
step * Z`` (every integer multiple of ``step``) inside the ray's ``[s_enter, s_exit]``
interval from a slab test against the support box; samples outside contribute nothing,
so rays are only processed inside their interval. For axis-aligned views of
:func:`~core.render.camera.orthographic_view` with ``step = 1`` every sample is a voxel
centre.  Perspective views (:class:`core.render.perspective.PerspectiveView`) cast each
pixel's ray from the eye along its own direction, ``s`` the distance from the eye (only
``s >= 0`` is seen).  Each sample stands for the step centred on it, except where a
ray's interval starts at an eye inside the volume (the first sample, at the eye, stands
for ``[0, step / 2]``, so the sum starts where the ray does) and where it is cut short
by a caller's ``s_max`` (the last sample stands for the rest, up to ``s_max``).

Performance
-----------
Rays are processed in chunks of whole image rows (:data:`CHUNK_RAYS` rays, so
scratch memory is bounded whatever the image size), grouped in 16 x 16 pixel
tiles for cache-coherent gathers and ordered by their tile's longest ray so the
tiles still marching at depth step ``j`` are a prefix of the chunk.  The only
Python loop is over depth steps; each step is a few vectorised passes over the
live rays: float32 positions, flat indices into the zero-padded volume,
``np.take`` gathers (4 per sample on the paired layout, see :class:`_Trilinear`)
and an in-place lerp.  Memory of :func:`raycast`, beyond the caller's density: the RGBA
result (:data:`BYTES_PER_PIXEL` = 16 bytes per pixel; the rays accumulate straight into
it), the padded (paired) copy of the volume, 8 bytes per voxel (4 above
:data:`PAIR_BYTES_MAX`), and at most :data:`SCRATCH_BYTES` of per-chunk scratch.  Images
of more than :data:`MAX_PIXELS` pixels are refused up front, so at that limit (8192 x 8192)
the ray caster holds 1 GiB of result plus the volume copy and the scratch.
"""

from __future__ import annotations

import numpy as np

from ..errors import CvrInputError, CvrSettingsError
from .camera import View
from .composite import aggregate_avg, composite_front_to_back, mean_depth, xray_alpha
from .perspective import PerspectiveView
from .transfer import TransferFunction

__all__ = ["MAX_PIXELS", "line_integrals", "march", "raycast", "ray_intervals", "supersampled"]

#: Rays per chunk (the scratch of one chunk stays under :data:`SCRATCH_BYTES`).
CHUNK_RAYS = 1 << 16

#: Bound on the memory :func:`raycast` and :func:`line_integrals` use besides their result
#: and the padded volume copy: the sampler's buffers and one chunk's rays (about 400 bytes
#: per ray of :data:`CHUNK_RAYS`, pinhole views included).
SCRATCH_BYTES = 48 << 20

#: Smallest accepted sampling step (voxels).
MIN_STEP = 1e-3

#: Side of the square pixel tiles rays are grouped in (cache locality).
TILE = 16

#: Largest paired copy of the volume the sampler makes (bytes); beyond it, 8 gathers.
PAIR_BYTES_MAX = 1 << 30

#: Largest image (width x height) accepted: its RGBA result takes
#: :data:`BYTES_PER_PIXEL` bytes per pixel (1 GiB at this limit).
MAX_PIXELS = 1 << 26

#: Bytes per pixel of the whole-image buffers: the float32 RGBA result, which the rays
#: accumulate into (colour and opacity channels) and finish in place.
BYTES_PER_PIXEL = 16

#: Early-terminated rays are removed from the working set every this many steps.
_COMPACT_EVERY = 8


def _check_density(density: np.ndarray) -> np.ndarray:
    a = np.asarray(density)
    if a.ndim != 3 or min(a.shape) < 1:
        raise CvrInputError(f"density must be a non-empty 3-D array, got shape {a.shape}")
    if a.dtype.kind not in "biuf":
        raise CvrInputError(f"density must be numeric, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.float32)
    if not np.isfinite(a).all():
        raise CvrInputError("density contains NaN or Inf; clean the volume before rendering")
    return a


def _check_step(step: float) -> float:
    try:
        s = float(step)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"step must be a number, got {step!r}") from None
    if not (np.isfinite(s) and s >= MIN_STEP):
        raise CvrSettingsError(f"step must be a finite number of voxels >= {MIN_STEP}, got {step}")
    return s


def _check_image_size(view: View | PerspectiveView) -> None:
    """Refuse an image whose whole-image buffers would exceed :data:`MAX_PIXELS` pixels."""
    n = int(view.width) * int(view.height)
    if n > MAX_PIXELS:
        gib = n * BYTES_PER_PIXEL / 2**30
        raise CvrSettingsError(
            f"image of {view.width}x{view.height} = {n:,} pixels exceeds the ray caster's limit "
            f"MAX_PIXELS = 2**26 = {MAX_PIXELS:,} (its result alone would take {gib:.1f} GiB); "
            "use a smaller view size"
        )


def ray_intervals(
    origins: np.ndarray, u: np.ndarray, shape: tuple[int, int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays ``origins + s u`` against the interpolant's support ``[-1, n]``.

    Parameters
    ----------
    origins : ndarray, float64, shape (R, 3)
        Ray points at ``s = 0`` in array-index coordinates.
    u : ndarray, float64, shape (3,) or (R, 3)
        Unit ray direction, one for all rays or one per ray.
    shape : tuple of 3 ints
        Volume shape.

    Returns
    -------
    s_enter, s_exit : ndarray, float64, shape (R,)
        Index-space distances where each ray enters and leaves the box; rays that miss
        it get ``s_enter = 1, s_exit = 0`` (an empty interval).
    """
    r = origins.shape[0]
    u = np.broadcast_to(np.asarray(u, np.float64), (r, 3))
    s_in = np.full(r, -np.inf)
    s_out = np.full(r, np.inf)
    hit = np.ones(r, bool)
    for ax in range(3):
        lo, hi = -1.0, float(shape[ax])
        o = origins[:, ax]
        ua = u[:, ax]
        flat = ua == 0.0
        hit &= ~flat | ((o > lo) & (o < hi))
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(flat, -np.inf, (lo - o) / ua)
            b = np.where(flat, np.inf, (hi - o) / ua)
        np.maximum(s_in, np.minimum(a, b), out=s_in)
        np.minimum(s_out, np.maximum(a, b), out=s_out)
    hit &= s_in < s_out
    s_in[~hit] = 1.0
    s_out[~hit] = 0.0
    return s_in, s_out


def _rays(view: View | PerspectiveView, rows: slice) -> tuple[np.ndarray, np.ndarray]:
    """Each ray's point at ``s = 0`` (R, 3) and unit direction ((3,) shared, or (R, 3))."""
    if isinstance(view, PerspectiveView):
        d = view.ray_directions(rows).reshape(-1, 3)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.broadcast_to(view.eye, d.shape).copy(), d
    return view.ray_origins(rows).reshape(-1, 3), view.view_dir


def _check_view(view: object) -> None:
    if not isinstance(view, View | PerspectiveView):
        raise CvrSettingsError(f"view must be a View or PerspectiveView, got {type(view).__name__}")


class _Trilinear:
    """Trilinear sampler of the zero-padded volume, with scratch buffers reused per step.

    State: a zero-padded copy of the volume (shape ``n + 2``, so all eight neighbours
    of any point of the support exist and no bounds checks are needed) and scratch
    buffers laid out coordinate-major, ``(3, m)``/``(8, m)``, so every elementwise
    pass is contiguous.  When it fits in :data:`PAIR_BYTES_MAX` the padded volume is
    stored as pairs ``(a[..., k], a[..., k + 1])`` (8 bytes per voxel) so that one
    gather fetches both axis-2 neighbours: four gathers per sample instead of eight,
    about 40 % less gather time.
    """

    def __init__(self, density: np.ndarray, max_rays: int) -> None:
        n = density.shape
        p1, p2 = n[1] + 2, n[2] + 2
        r = max_rays
        self.paired = (n[0] + 2) * p1 * (p2 - 1) * 8 <= PAIR_BYTES_MAX
        if self.paired:
            pairs = np.zeros((n[0] + 2, p1, p2 - 1, 2), np.float32)
            pairs[1:-1, 1:-1, 1:, 0] = density
            pairs[1:-1, 1:-1, :-1, 1] = density
            self.flat = pairs.view(np.complex64).reshape(-1)
            s1 = p2 - 1
            s0 = p1 * s1
            offs = [0, s1, s0, s0 + s1]
            self._v = np.empty((4, r), np.complex64)
        else:
            pad = np.zeros((n[0] + 2, p1, p2), np.float32)
            pad[1:-1, 1:-1, 1:-1] = density
            self.flat = pad.reshape(-1)
            s1 = p2
            s0 = p1 * s1
            offs = [0, 1, s1, s1 + 1, s0, s0 + 1, s0 + s1, s0 + s1 + 1]
            self._v = np.empty((8, r), np.float32)
        self.strides = (s0, s1)
        self.offs = np.array(offs, np.intp)[:, None]
        # Padded coordinates are clipped to [0, n_a + 1] and their floor to <= n_a, so the
        # upper neighbour floor + 1 <= n_a + 1 is inside the padded array; at q = n_a + 1
        # the fraction is 1 and the sample is exactly the zero padding.
        self.fmax = np.array(n, np.float32)[:, None]
        self.qmax = self.fmax + np.float32(1)
        self.q = np.empty((3, r), np.float32)
        self._fl = np.empty((3, r), np.float32)
        self._i = np.empty((3, r), np.intp)
        self._base = np.empty(r, np.intp)
        self._idx = np.empty((len(offs), r), np.intp)
        self._v4 = np.empty((4, r), np.float32)
        self._v2 = np.empty((2, r), np.float32)
        self._out = np.empty(r, np.float32)

    def positions(self, o: np.ndarray, s: float, u: np.ndarray) -> np.ndarray:
        """Padded sample positions ``o + s u`` (3, m) float32, in the scratch buffer ``q``."""
        q = np.multiply(np.float32(s), u, out=self.q[:, : o.shape[1]])  # (3, 1) -> (3, m)
        q += o
        return q

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Sample at padded coordinates ``q`` (3, m) float32 (overwritten); returns (m,) float32.

        A point with padded coordinate 0 on any axis lies on the zero padding and
        samples to exactly 0.
        """
        m = q.shape[1]
        np.clip(q, np.float32(0), self.qmax, out=q)
        fl = np.floor(q, out=self._fl[:, :m])
        np.minimum(fl, self.fmax, out=fl)
        q -= fl  # q now holds the fractional parts
        i = self._i[:, :m]
        i[...] = fl
        base = self._base[:m]
        s0, s1 = self.strides
        np.multiply(i[0], s0, out=base)
        base += i[2]
        i[1] *= s1
        base += i[1]
        idx = np.add(base[None, :], self.offs, out=self._idx[:, :m])
        v = np.take(self.flat, idx, out=self._v[:, :m], mode="clip")
        # Lerp along axis 2, then 1, then 0 (corner order 4*d0 + 2*d1 + d2).
        if self.paired:
            lo_hi = v.view(np.float32)  # (4, 2m): lower/upper axis-2 neighbour interleaved
            lo, hi = lo_hi[:, 0::2], lo_hi[:, 1::2]
        else:
            lo, hi = v[0::2], v[1::2]
        v4 = np.subtract(hi, lo, out=self._v4[:, :m])
        v4 *= q[2]
        v4 += lo
        v2 = np.subtract(v4[1::2], v4[0::2], out=self._v2[:, :m])
        v2 *= q[1]
        v2 += v4[0::2]
        out = np.subtract(v2[1], v2[0], out=self._out[:m])
        out *= q[0]
        out += v2[0]
        return out


def _chunks(view: View | PerspectiveView):
    """Row slices of at most :data:`CHUNK_RAYS` rays (a multiple of the tile height)."""
    rows = max(1, CHUNK_RAYS // view.width)
    if rows > TILE:
        rows -= rows % TILE
    for r0 in range(0, view.height, rows):
        yield slice(r0, min(view.height, r0 + rows))


def _max_chunk(view: View | PerspectiveView) -> int:
    return max(s.stop - s.start for s in _chunks(view)) * view.width


class _Batch:
    """The rays of one chunk of image rows, ordered for marching.

    State (all in marching order, shrinking when rays are retired):
    ``ids`` flat pixel index, ``o`` (3, R) float32 padded position of each ray's
    first sample (computed in float64, so far-away ``t = 0`` planes cost no
    precision), ``nst`` number of samples, ``neg_tmax`` minus the largest sample
    count of the ray's tile (ascending), ``s0`` the distance of its first sample and
    ``first_len`` / ``last_len`` (None when every sample is one step) the lengths its
    first and last samples stand for (module docstring).  Sample ``j`` of a ray is at
    ``o + j step u``.

    Rays are grouped in ``TILE x TILE`` pixel tiles (spatially coherent gathers),
    tiles sorted by their longest ray; at depth step ``j`` the tiles still marching
    are a prefix, and rays of those tiles that have run out of samples are sent to
    the zero padding.
    """

    def __init__(
        self,
        view: View | PerspectiveView,
        rows: slice,
        shape: tuple[int, int, int],
        step: float,
        s_max: np.ndarray | None = None,
    ):
        w = view.width
        o, u = _rays(view, rows)
        s_in, s_out = ray_intervals(o, u, shape)  # s = 0 at the ray origins (or the eye)
        at_eye = None
        if u.ndim == 2:  # perspective: only what lies in front of the eye
            at_eye = (s_in < 0.0) & (s_out > 0.0)  # rays that start at an eye inside
            s_in = np.maximum(s_in, 0.0)
        limited = None
        if s_max is not None:  # rays stop there (NaN: no limit)
            lim = s_max[rows].reshape(-1).astype(np.float64)
            limited = lim < s_out
            s_out = np.where(limited, lim, s_out)
        k0 = np.ceil(s_in / step)
        nst = np.maximum(np.floor(s_out / step) - k0 + 1, 0).astype(np.int64)
        k0[nst == 0] = 0
        pix = np.arange(nst.shape[0])
        r, c = np.divmod(pix, w)
        ntc = -(-w // TILE)
        tile = (r // TILE) * ntc + c // TILE
        tmax = np.zeros(int(tile[-1]) + 1, np.int64)
        np.maximum.at(tmax, tile, nst)
        neg_tmax = -tmax[tile]
        order = np.lexsort((pix, tile, neg_tmax))
        self.ids = order + rows.start * w
        uo = u[order] if u.ndim == 2 else u
        first = o[order] + (k0[order] * step)[:, None] * uo + 1.0
        self.o = np.ascontiguousarray(first.T, dtype=np.float32)
        # sample j of a ray is at o + j step u: one direction for all, or one per ray
        self.u = np.ascontiguousarray(np.reshape(uo.T, (3, -1)), dtype=np.float32)
        self.nst = nst[order]
        self.neg_tmax = neg_tmax[order]
        self.s0 = (k0[order] * step).astype(np.float32)  # distance of each ray's first sample
        # A sample stands for the step centred on it.  A ray stopped by s_max gives its last
        # sample the length up to s_max instead, so that what lies behind can start exactly
        # there (no seam of half a step that comes and goes with the ray's angle).
        # Likewise a ray that starts at an eye inside the volume starts there, not half a
        # step before it: its first sample stands for [0, step / 2].  (Rays entering the
        # support from outside meet the interpolant's zero there, so they keep whole steps.)
        self.first_len = self.last_len = None
        eye_in = at_eye is not None and bool(at_eye.any())
        if eye_in or limited is not None:
            h = 0.5 * step
            s_first, s_last = k0 * step, (k0 + nst - 1) * step
            lo_first = np.where(at_eye, s_in, s_first - h) if eye_in else s_first - h
            hi_last = np.where(limited, s_out, s_last + h) if limited is not None else s_last + h
            one = nst == 1  # one sample: it stands for the whole interval

            def length(x):
                return np.where(nst > 0, np.clip(x, 0.0, 2 * step), step).astype(np.float32)

            if eye_in:
                self.first_len = length(np.where(one, hi_last, s_first + h) - lo_first)[order]
            if limited is not None:
                self.last_len = length(hi_last - np.where(one, lo_first, s_last - h))[order]

    def samples(self, sampler: _Trilinear, step: float):
        """Yield ``(m, D)`` per depth step: the first ``m`` rays' samples ``D`` (m,) float32."""
        j = 0
        while True:
            m = int(np.searchsorted(self.neg_tmax, -j, side="left"))
            if m == 0:
                return
            u = self.u if self.u.shape[1] == 1 else self.u[:, :m]
            q = sampler.positions(self.o[:, :m], j * step, u)
            q[0] *= self.nst[:m] > j  # exhausted rays -> padded axis-0 coordinate 0 -> D = 0
            yield m, sampler(q)
            j += 1

    def retire(self, keep: np.ndarray) -> None:
        """Keep only the rays at positions ``keep`` (ascending), preserving the order."""
        self.ids, self.nst = self.ids[keep], self.nst[keep]
        self.neg_tmax, self.o = self.neg_tmax[keep], self.o[:, keep]
        self.s0 = self.s0[keep]
        if self.first_len is not None:
            self.first_len = self.first_len[keep]
        if self.last_len is not None:
            self.last_len = self.last_len[keep]
        if self.u.shape[1] > 1:
            self.u = self.u[:, keep]

    def lengths(self, m: int, j: int, step: np.float32) -> np.float32 | np.ndarray:
        """Path length of sample ``j`` of the first ``m`` rays: ``step``, but for the first
        sample of rays from an eye inside the volume and the last of rays stopped by
        ``s_max`` (the part of its step inside the ray's interval)."""
        if j == 0 and self.first_len is not None:
            return self.first_len[:m]  # a ray of one sample: first and last are the same
        if self.last_len is None:
            return step
        return np.where(self.nst[:m] - 1 == j, self.last_len[:m], step)


def line_integrals(
    density: np.ndarray,
    view: View | PerspectiveView,
    step: float = 1.0,
    s_max: np.ndarray | None = None,
) -> np.ndarray:
    """X-ray image: the line integral of the density along every pixel's ray (Eq. 17).

    Riemann sum ``sum_k len_k D(p(s_k))``, ``len_k = step`` but at the ends described in
    the module docstring, of the trilinear interpolant (zero outside
    the volume) at ``s_k in step * Z`` (index-space length; see the module docstring).

    Parameters
    ----------
    density : ndarray, shape (n0, n1, n2)
        Normalised density ``D`` in array-index order (converted to float32; not clamped).
    view : View or PerspectiveView
    step : float
        Sample spacing in voxels of index-space length, ``>= 0.001``.
    s_max : ndarray, shape (H, W), optional
        Each ray's integral stops at this distance (index-space length from the ray's
        ``s = 0``, the eye for pinhole views; NaN: no limit), as in :func:`march`.

    Returns
    -------
    ndarray, float32, shape (H, W)
        Row 0 is the top scanline.  Units: density x voxels.

    Raises
    ------
    CvrInputError
        Density not a finite numeric 3-D array.
    CvrSettingsError
        Bad step, or an image of more than :data:`MAX_PIXELS` pixels.
    """
    _check_view(view)
    _check_image_size(view)
    d = _check_density(density)
    step = _check_step(step)
    out = np.empty((view.height, view.width), np.float32)
    _integrate_into(out.reshape(-1), d, view, step, s_max)
    return out


def _integrate_into(
    flat_out: np.ndarray,
    d: np.ndarray,
    view: View | PerspectiveView,
    step: float,
    s_max: np.ndarray | None,
) -> None:
    """:func:`line_integrals` of checked arguments, written into ``flat_out`` (H * W,), which
    may be a strided view (a channel of the RGBA result)."""
    sampler = _Trilinear(d, _max_chunk(view))
    for rows in _chunks(view):
        batch = _Batch(view, rows, d.shape, step, s_max)
        acc = np.zeros(batch.ids.shape[0], np.float64)
        step32 = np.float32(step)
        for j, (m, dv) in enumerate(batch.samples(sampler, step)):
            if batch.last_len is None and batch.first_len is None:
                acc[:m] += dv
            else:
                acc[:m] += dv * (batch.lengths(m, j, step32) / step32)
        flat_out[batch.ids] = acc * step


def raycast(
    density: np.ndarray,
    view: View | PerspectiveView,
    tf: TransferFunction,
    step: float = 1.0,
    early_exit: float = 1e-4,
) -> np.ndarray:
    """Ground-truth front-to-back ray casting (Eqs. 19-20) of the normalised density.

    Every sample ``D`` is one segment of length ``step`` (at an eye inside the volume, the
    first one half a step: the module docstring): opacity
    ``O_v = 1 - (1 - O(D))**step`` (``= O(D)`` for ``step = 1``) and premultiplied colour
    ``C(D) O_v`` from :func:`core.render.composite.aggregate_avg`, accumulated with
    :func:`core.render.composite.composite_front_to_back`.  For ``"xray"`` the image is
    ``k`` times :func:`line_integrals` with alpha :func:`core.render.composite.xray_alpha`.

    Parameters
    ----------
    density : ndarray, shape (n0, n1, n2)
        Normalised density in array-index order (values nominally in [0, 1]).
    view : View or PerspectiveView
    tf : TransferFunction
    step : float
        Sample spacing in voxels (index-space length), ``>= 0.001``.
    early_exit : float
        Rays stop once their opacity exceeds ``1 - early_exit`` (0 disables), in [0, 1).
        Checked every 8 samples; a ray keeps compositing exactly until it is retired.

    Returns
    -------
    ndarray, float32, shape (H, W, 4)
        Premultiplied RGBA, row 0 at the top.

    Raises
    ------
    CvrSettingsError
        Bad ``tf``, ``step`` or ``early_exit``, or an image of more than
        :data:`MAX_PIXELS` pixels (refused before anything is allocated).
    """
    if not isinstance(tf, TransferFunction):
        raise CvrSettingsError(f"tf must be a TransferFunction, got {type(tf).__name__}")
    try:
        ee = float(early_exit)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"early_exit must be a number, got {early_exit!r}") from None
    if not (0.0 <= ee < 1.0):
        raise CvrSettingsError(f"early_exit must be within [0, 1), got {early_exit!r}")
    _check_view(view)
    _check_image_size(view)
    d = _check_density(density)
    step = _check_step(step)
    # The rays accumulate into the result's channels and are finished there, chunk by chunk
    # (the same values as finish_rgba of separate accumulators, without their memory).
    out = np.zeros((view.height, view.width, 4), np.float32)
    flat = out.reshape(-1, 4)
    if tf.kind == "xray":
        _integrate_into(flat[:, 0], d, view, step, None)
    else:
        _march_into(flat[:, : 1 if tf.is_grey else 3], flat[:, 3], None, d, view, tf, step, ee)
    for r0 in range(0, flat.shape[0], CHUNK_RAYS):
        part = flat[r0 : r0 + CHUNK_RAYS]
        if tf.kind == "xray":
            part[:, 0] *= np.float32(tf.k)
            part[:, 3] = xray_alpha(part[:, 0], 1.0)
        if tf.kind == "xray" or tf.is_grey:
            part[:, 1] = part[:, 0]
            part[:, 2] = part[:, 0]
    return out


def march(
    density: np.ndarray,
    view: View | PerspectiveView,
    tf: TransferFunction,
    step: float = 1.0,
    early_exit: float = 1e-4,
    s_max: np.ndarray | None = None,
    depth: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The compositing loop of :func:`raycast` (opacity transfer functions), its
    accumulators returned: premultiplied colour (H, W, C), opacity (H, W) and, with
    ``depth``, the opacity-weighted mean sample distance ``s`` (index-space length from
    the ray's ``s = 0``, the eye for pinhole views; ``inf`` where nothing is seen).

    ``s_max`` (H, W), when given, stops each ray at that distance (NaN: no limit), so that
    the segment ``[0, s_max]`` can be composited in front of what lies behind it
    (:mod:`core.render.perspective_split`).  ``density`` must be float32 (``_check_density``).
    """
    h, w = view.height, view.width
    nch = 1 if tf.is_grey else 3
    acc_rgb_img = np.zeros((h * w, nch), np.float32)
    acc_a_img = np.zeros(h * w, np.float32)
    dep_img = (np.zeros(h * w, np.float32), np.zeros(h * w, np.float32)) if depth else None
    _march_into(acc_rgb_img, acc_a_img, dep_img, density, view, tf, step, early_exit, s_max)
    dep = None
    if depth:
        dep = mean_depth(*dep_img).astype(np.float32).reshape(h, w)
    return acc_rgb_img.reshape(h, w, nch), acc_a_img.reshape(h, w), dep


def _march_into(
    acc_rgb_img: np.ndarray,
    acc_a_img: np.ndarray,
    dep_img: tuple[np.ndarray, np.ndarray] | None,
    d: np.ndarray,
    view: View | PerspectiveView,
    tf: TransferFunction,
    step: float,
    early_exit: float,
    s_max: np.ndarray | None = None,
) -> None:
    """The loop of :func:`march`, accumulating into the given (H * W, C) colour and (H * W,)
    opacity arrays (which may be strided views of the RGBA result) and, with ``dep_img``,
    the depth numerator and weight (H * W,) each."""
    depth = dep_img is not None
    dnum_img, dw_img = dep_img if depth else (None, None)
    nch = acc_rgb_img.shape[1]
    sampler = _Trilinear(d, _max_chunk(view))
    step32 = np.float32(step)
    ee = float(early_exit)
    thresh = np.float32(1.0 - ee)
    for rows in _chunks(view):
        batch = _Batch(view, rows, d.shape, step, s_max)
        R = batch.ids.shape[0]
        acc_rgb = np.zeros((R, nch), np.float32)
        acc_a = np.zeros(R, np.float32)
        dnum = np.zeros(R, np.float32) if depth else None
        dw = np.zeros(R, np.float32) if depth else None
        for j, (m, dv) in enumerate(batch.samples(sampler, step)):
            rgb, a = aggregate_avg(tf, dv, batch.lengths(m, j, step32), compact=True)
            if depth:  # the light this sample adds, at its distance
                wgt = (np.float32(1) - acc_a[:m]) * a
                dw[:m] += wgt
                dnum[:m] += wgt * (batch.s0[:m] + np.float32(j * step))
            composite_front_to_back(acc_rgb[:m], acc_a[:m], rgb, a)
            if ee > 0.0 and (j + 1) % _COMPACT_EVERY == 0:
                done = acc_a[:m] > thresh
                if done.any():
                    # Store the finished rays and drop them from the batch.
                    fin = np.flatnonzero(done)
                    acc_rgb_img[batch.ids[fin]] = acc_rgb[fin]
                    acc_a_img[batch.ids[fin]] = acc_a[fin]
                    if depth:
                        dnum_img[batch.ids[fin]] = dnum[fin]
                        dw_img[batch.ids[fin]] = dw[fin]
                    keep = np.concatenate([np.flatnonzero(~done), np.arange(m, acc_a.shape[0])])
                    batch.retire(keep)
                    acc_rgb, acc_a = acc_rgb[keep], acc_a[keep]
                    if depth:
                        dnum, dw = dnum[keep], dw[keep]
        acc_rgb_img[batch.ids] = acc_rgb
        acc_a_img[batch.ids] = acc_a
        if depth:
            dnum_img[batch.ids] = dnum
            dw_img[batch.ids] = dw


#: Fine pixels ray cast per band of output rows by :func:`supersampled`.
SUPERSAMPLE_BAND_PIXELS = 1 << 22


def _sub_view(view: View | PerspectiveView, k: int, r0: int, r1: int):
    """The ``k`` times finer grid of output rows ``[r0, r1)``: fine pixel ``(c', r')`` has its
    centre at output pixel coordinates ``((c' + 1/2) / k, r0 + (r' + 1/2) / k)``."""
    if isinstance(view, View):
        M = view.pixel_to_index.copy()
        M[:3, :2] /= k
        M[:3, 3] += M[:3, 1] * (r0 * k)
        return View(M, view.width * k, (r1 - r0) * k)
    K = view.pixel_to_ray.copy()
    K[:, :2] /= k
    K[:, 2] += K[:, 1] * (r0 * k)
    return PerspectiveView(view.eye, K, view.width * k, (r1 - r0) * k)


def supersampled(
    density: np.ndarray,
    view: View | PerspectiveView,
    tf: TransferFunction,
    samples: int = 4,
    step: float = 1.0,
    early_exit: float = 1e-4,
) -> np.ndarray:
    """:func:`raycast` at ``samples x samples`` rays per pixel on a regular grid, averaged:
    the antialiased ground truth (a box filter over each pixel) for views whose pixels are
    wider than the voxels, where one ray per pixel aliases.

    Premultiplied RGBA float32 (H, W, 4), as :func:`raycast`.  The fine rays are cast in
    bands of output rows (about :data:`SUPERSAMPLE_BAND_PIXELS` fine pixels each), so memory
    stays that of one band; the time is ``samples^2`` that of :func:`raycast`.
    """
    if (
        isinstance(samples, bool)
        or not isinstance(samples, int | np.integer)
        or not (1 <= samples <= 16)
    ):
        raise CvrSettingsError(f"samples must be an integer in 1..16, got {samples!r}")
    _check_view(view)
    _check_image_size(view)
    k = int(samples)
    if k == 1:
        return raycast(density, view, tf, step, early_exit)
    out = np.zeros((view.height, view.width, 4), np.float32)
    rows = max(1, SUPERSAMPLE_BAND_PIXELS // (view.width * k * k))
    for r0 in range(0, view.height, rows):
        r1 = min(view.height, r0 + rows)
        img = raycast(density, _sub_view(view, k, r0, r1), tf, step, early_exit)
        out[r0:r1] = img.reshape(r1 - r0, k, view.width, k, 4).mean(axis=(1, 3))
    return out
