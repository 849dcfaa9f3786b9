"""Subcube projection images by the Fourier projection-slice theorem (paper Sec. 3.1).

For an affine orthographic view ``p(c, r, t) = M @ [c + 1/2, r + 1/2, t, 1]`` write
``L = M[:3, :3]`` (columns: one pixel right, one pixel down, the view step) and
``d = L[:, 2]``.  The projection of a subcube ``f`` (line integrals along the
view, in index-space length) has the 2-D Fourier transform (Eqs. 6-10 in 3-D)

    G(w) = |d| / |det L| * DTFT_f(k(w)) * exp(-2 pi i w . s0),   k(w) = L^-T [w_c, w_r, 0]

where ``w`` is in cycles per pixel, ``k(w)`` is the central slice through the
subcube's spectrum perpendicular to the view (``k . d = 0``), and ``s0`` the
projected position of the subcube's local origin.  A subcube's projection image is
the inverse 2-D FFT of ``G`` sampled on its window of ``S_r x S_c`` pixels (odd
sizes, so the band [-1/2, 1/2) cycles/pixel has no ambiguous Nyquist bin), after
a phase ramp that puts the samples exactly on the image's pixel centres (no
resampling step is needed to place the subcube).

Two ways to evaluate the slice ``DTFT_f(k)`` from the stored DHT coefficients:

``exact`` (default)
    Trigonometric interpolation of the stored spectrum: ``DTFT_f(k) = sum_u F(u)
    prod_a D(k_a, u_a)`` with the Dirichlet factor ``D(kappa, u) = sum_x exp(2 pi i
    (u/m - kappa) x)`` summed over the subcube's *own* voxels only, so overlapped
    (n+2)^3 subcubes contribute exactly their own voxels' mass (no double counting,
    Eq. 15 holds exactly).  The slice points are the same for every subcube, so the
    whole stage is one precomputed view operator applied to all subcubes of a batch
    with a single matrix product (BLAS), followed by one batched phase ramp and one
    batched inverse real FFT.  The result is the projection of the band-limited
    interpolant of the voxels, band-limited at the pixel grid's Nyquist frequency;
    when pixels are larger than voxels no detail beyond what a pixel can show is
    computed (level of detail comes for free).
``trilinear`` (the paper's scheme)
    Zero-pad the subcube to ``P = m + Z`` (done on the batch in the frequency
    domain through the equivalent inverse FFT, pad, FFT), then interpolate the slice
    points trilinearly between the ``P^3`` DFT samples.  Trilinear interpolation in
    frequency multiplies the subcube by a sinc^2 window in space, which is the
    error the paper's Table 3 measures.

Which kernel weights the slice (``kernel``):

``band``
    The voxel band: slice points with any ``|k_a| > 1/2`` are dropped (beyond it the DTFT
    only repeats the voxel lattice; keeping it would draw the lattice as dots in magnified
    views).  This is the projection of the band-limited interpolant; axis-aligned views with
    pixel centres on voxel centres are exact with it (the slice points fall on the DFT grid).
``tent`` (used for every other view)
    The spectrum of the trilinear interpolant, ``DTFT(k) * prod_a sinc^2(k_a)``: its
    projection is what the ray caster integrates and has compact support (one voxel past the
    subcube), so subcube images do not ring.  The image is computed on a 3x finer grid (the
    slice spans +-1.5 cycles per pixel) and decimated to the pixel centres, which is the
    paper's oversized-slice-then-decimate step; the frequencies beyond are truncated.
    Measured on the CT head: oblique X-ray MSE 0.014-0.023 against 0.76-1.59 with ``band``.
``bilinear`` (layer compositing on the base plane, :mod:`core.render.shear_warp`)
    Each voxel plane along the slab axis ``a`` resampled bilinearly where a ray crosses it,
    the sampling of classic shear-warp: ``DTFT(k) * sinc^2(k_b) * sinc^2(k_c)`` over the two
    in-plane axes only (``tent`` without the factor along ``a``, which smears every plane by
    up to a pixel along the shear).  The weights are separable in the base plane's columns
    and rows, so they fold into the slice's two Dirichlet factors, and the row factor into
    the inverse DFT (:func:`_project_separable`).  Against voxel ray casting it does as well
    as ``tent`` or better on CT data with slabs of two voxels or more, worse with one slab
    per voxel on dense blobs (:data:`core.render.pipeline.LAYER_KERNEL` names the measurements).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..codec import hartley
from ..errors import CvrSettingsError
from .camera import View

__all__ = [
    "SCHEMES",
    "ProjectionPlan",
    "plan_projection",
    "project_blocks",
    "window_starts",
    "OPERATOR_BYTES",
]

SCHEMES = ("exact", "trilinear")
KERNELS = ("band", "tent", "bilinear")
OPERATOR_BYTES = 256 << 20  # cache the view operator when it is at most this large
#: Slice points of one view plan's window (its operator holds m^2 or m^3 complex values per
#: point); larger windows are refused before anything is allocated.  The benchmark views
#: use 10^3-10^4.
MAX_SLICE_POINTS = 1 << 20
#: Stored subcube sizes from which general views use :func:`_slice_planes` rather than the
#: dense operator: the plane form is cheaper to set up and to apply from m = 8 on, while at
#: m = 6 the dense operator is as fast or faster.
PLANES_MIN_M = 8


@dataclass
class ProjectionPlan:
    """View-dependent constants shared by every subcube of one render.

    Attributes
    ----------
    n, overlap, m : int
        Owned subcube size, overlap, stored size.
    size : (S_r, S_c)
        Window of each subcube's projection image, pixels (odd).
    lo : (2,) float
        Offset of the window's first pixel centre from the projected local origin
        minus the margin (pixel units, column then row).
    scheme : str
    pad : int
        Zero padding (trilinear scheme) / window margin in pixels (both schemes).
    """

    view: View
    n: int
    overlap: int
    m: int
    size: tuple[int, int]
    lo: np.ndarray
    scheme: str
    pad: int
    scale: float
    linv: np.ndarray
    k_points: np.ndarray  # (S_r, S_c//2+1, 3) slice points, cycles per voxel
    slabs: int = 1
    slab_axis: int = 0
    band: np.ndarray | None = None  # slice weights: voxel-band mask (bool) or tent spectrum
    oversample: int = 1
    _operator: np.ndarray | None = field(default=None, repr=False)
    _indicator: np.ndarray | None = field(default=None, repr=False)
    _separable: dict | None = field(default=None, repr=False)
    _planes: dict | None = field(default=None, repr=False)
    _ranges: tuple | None = field(default=None, repr=False)

    @property
    def n_points(self) -> int:
        return int(self.k_points.shape[0] * self.k_points.shape[1])

    def slab_ranges(self) -> list[tuple[int, int]]:
        """Own-voxel index ranges ``[a, b)`` (relative to the own origin) of the depth slabs
        along ``slab_axis``, in front-to-back order for this view."""
        key = (self.n, self.slabs, bool(self.view.view_dir[self.slab_axis] < 0))
        if self._ranges is None or self._ranges[0] != key:
            edges = np.linspace(0, self.n, self.slabs + 1).round().astype(int)
            rng = [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]
            if key[2]:
                rng.reverse()
            self._ranges = (key, rng)
        return list(self._ranges[1])


def _window(view: View, n: int, margin: int) -> tuple[tuple[int, int], np.ndarray]:
    """Odd window size (rows, cols) and its start offset relative to the projected origin."""
    linv = np.linalg.inv(view.pixel_to_index[:3, :3])
    corners = np.array(np.meshgrid([0, n - 1], [0, n - 1], [0, n - 1], indexing="ij")).reshape(
        3, -1
    )
    proj = linv[:2] @ corners  # (2, 8): projected own-voxel corners relative to the own origin
    lo = proj.min(axis=1) - margin
    hi = proj.max(axis=1) + margin
    ext = np.ceil(hi - lo).astype(int) + 2  # +1 sample for the sub-pixel start, +1 rounding
    size_c, size_r = (int(e) | 1 for e in ext)  # odd sizes
    return (size_r, size_c), lo


def plan_projection(
    view: View,
    n: int,
    overlap: int,
    scheme: str = "exact",
    pad: int | None = None,
    slabs: int = 1,
    kernel: str = "band",
    oversample: int | None = None,
) -> ProjectionPlan:
    """Precompute what one view needs for all subcubes (window, slice points, operator).

    Parameters
    ----------
    view : View
        The orthographic view (array-index frame).
    n, overlap : int
        Subcube size and stored overlap (0 or 1).
    scheme : {"exact", "trilinear"}
    pad : int, optional
        Window margin in pixels and, for ``trilinear``, the zero padding Z (default n//2).
    slabs : int
        Split each subcube into this many depth slabs along the index axis most parallel
        to the view, each projected on its own (exact scheme only).  The slabs are exact
        sub-sums of the subcube's own voxels, so X-ray sums are unchanged, while opacity
        compositing sees macro-voxels ``slabs`` times thinner along the ray without
        changing the stored subcube size.
    kernel : {"band", "tent", "bilinear"}
        Slice weights (module docstring); ``bilinear`` is defined by the slab axis (the
        index axis most parallel to the view).
    oversample : int, optional
        Compute the image on a grid this many times finer and decimate (default 3 for
        ``tent`` and ``bilinear``, whose per-subcube images must not ring past their
        footprint, 1 for ``band``).  Layer compositing (:mod:`core.render.shear_warp`) sums the
        images of a whole layer before use, so there 1 (truncated at the grid's Nyquist)
        suffices.
    """
    if scheme not in SCHEMES:
        raise CvrSettingsError(f"projection scheme must be one of {SCHEMES}, got {scheme!r}")
    pad = n // 2 if pad is None else int(pad)
    if pad < 0:
        raise CvrSettingsError(f"padding must be >= 0, got {pad}")
    m = n + 2 * overlap
    L = view.pixel_to_index[:3, :3]
    linv = np.linalg.inv(L)
    size, lo = _plan_window(view, n, m, pad, scheme)
    if kernel not in KERNELS:
        raise CvrSettingsError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    over = _checked_oversample(kernel, oversample, size)
    k, band, slab_axis = _slice_weights(view, linv, size, over, kernel)
    scale = float(np.linalg.norm(L[:, 2]) / abs(np.linalg.det(L)))
    if not (isinstance(slabs, int | np.integer) and 1 <= slabs <= n):
        raise CvrSettingsError(f"slabs must be an integer in 1..n ({n}), got {slabs!r}")
    if scheme != "exact":
        slabs = 1
    return ProjectionPlan(
        view=view,
        n=n,
        overlap=overlap,
        m=m,
        size=size,
        lo=lo,
        scheme=scheme,
        pad=pad,
        scale=scale,
        linv=linv,
        k_points=k,
        slabs=int(slabs),
        slab_axis=slab_axis,
        band=band,
        oversample=over,
    )


def _plan_window(
    view: View, n: int, m: int, pad: int, scheme: str
) -> tuple[tuple[int, int], np.ndarray]:
    """Window (rows, cols) of one subcube's image and its start offset (pixels, column/row)."""
    # The margin is at least two pixels: it holds the band-limited image's ringing
    # next to the footprint, which would otherwise wrap around the window.
    size, lo = _window(view, n, max(2, pad))
    if scheme == "trilinear":
        # The zero-padded P^3 spectrum is P-periodic in space: the window must be one
        # period, P x P, and hold the footprint (P = m + Z at least).
        side = max(size[0], size[1], m + pad)
        lo = lo - (side - np.array([size[1], size[0]])) / 2.0
        size = (side, side)
    return size, lo


def _checked_oversample(kernel: str, oversample: int | None, size: tuple[int, int]) -> int:
    """The oversampling factor (default per kernel), checked against the slice-point limit."""
    S_r, S_c = size
    over = (3 if kernel in ("tent", "bilinear") else 1) if oversample is None else int(oversample)
    if not 1 <= over <= 8:
        raise CvrSettingsError(f"oversample must be in 1..8, got {oversample!r}")
    points = over * S_r * (over * S_c // 2 + 1)
    if points > MAX_SLICE_POINTS:
        raise CvrSettingsError(
            f"one subcube's projection window would be {S_r}x{S_c} pixels ({points} slice "
            f"points, limit {MAX_SLICE_POINTS}): the pixels are far smaller than a voxel, or "
            "a pinhole eye is inside or next to the volume; move the camera back, render a "
            "smaller image, use a layer quality (fast, balanced or high, which split such "
            "views) or the raycast method"
        )
    return over


def _slice_weights(
    view: View, linv: np.ndarray, size: tuple[int, int], over: int, kernel: str
) -> tuple[np.ndarray, np.ndarray, int]:
    """Slice points ``k`` (S_r, S_c//2+1, 3) in cycles per voxel, their kernel weights and
    the slab axis (the index axis most parallel to the view)."""
    S_r, S_c = size
    # frequency spacing 1/S cycles per pixel; the tent kernel covers twice the band so that
    # the image is computed at half-pixel spacing and decimated (the paper's 2x slice)
    w_r = np.fft.fftfreq(over * S_r) * over  # cycles per pixel
    w_c = np.fft.rfftfreq(over * S_c) * over
    k = w_c[None, :, None] * linv[0][None, None, :] + w_r[:, None, None] * linv[1][None, None, :]
    # Beyond 1/2 cycle per voxel along any axis the DTFT only repeats the voxel lattice's
    # spectral replicas: keeping them would draw the lattice as dots and lines when pixels are
    # smaller than voxels.  The band-limited interpolant of the voxels stops there.
    band = np.all(np.abs(k) <= 0.5 + 1e-9, axis=-1)
    if kernel == "tent":
        # The trilinear interpolant of the voxels (what the ray caster integrates) has the
        # spectrum DTFT(k) * prod_a sinc^2(k_a): its projection has compact support (the
        # subcube plus one voxel), so per-subcube images do not ring past their footprint.
        band = np.prod(np.sinc(k) ** 2, axis=-1).astype(np.float32)
    slab_axis = int(np.argmax(np.abs(view.view_dir)))
    if kernel == "bilinear":  # the two in-plane axes of the slab axis' voxel planes
        plane = [x for x in range(3) if x != slab_axis]
        band = np.prod(np.sinc(k[..., plane]) ** 2, axis=-1).astype(np.float32)
    return k, band, slab_axis


def _dirichlet(kappa: np.ndarray, m: int, x_ref: int, start: int, count: int) -> np.ndarray:
    """``D(kappa, u) = sum_{x=start}^{start+count-1} exp(2 pi i (u x / m - kappa (x - x_ref)))``.

    Shape (P, m).  The inverse-DFT phase uses the stored coordinate ``x``; the slice
    phase is taken relative to ``x_ref`` (the first own voxel), which is where the caller
    places the subcube, so any sub-range of own voxels keeps one common origin.
    """
    x = np.arange(start, start + count, dtype=np.float64)
    u = np.arange(m, dtype=np.float64) / m
    # the exponential factors over x: a (P, count) by (count, m) product (P count + m count
    # exponentials instead of P m count)
    shift = np.exp(-2j * np.pi * np.asarray(kappa, np.float64).reshape(-1)[:, None] * (x - x_ref))
    return shift @ np.exp(2j * np.pi * np.outer(x, u))


def _operator_chunk(plan: ProjectionPlan, pts: slice, slab: tuple[int, int]) -> np.ndarray:
    """Complex operator (p, m^3) taking DHT coefficients to slice values of one depth slab."""
    m, ov, n = plan.m, plan.overlap, plan.n
    k = plan.k_points.reshape(-1, 3)[pts]
    D = []
    for a in range(3):
        lo, hi = slab if a == plan.slab_axis else (0, n)
        D.append(_dirichlet(k[:, a], m, ov, ov + lo, hi - lo))
    tf = D[0][:, :, None, None] * D[1][:, None, :, None] * D[2][:, None, None, :]
    tf = tf.reshape(len(k), m**3)
    # DHT -> DFT (Eq. 1 normalisation): F(u) = (H(u) + H(-u))/2 - i (H(u) - H(-u))/2,
    # so sum_u T(u) F(u) = sum_u H(u) [(1 - i)/2 T(u) + (1 + i)/2 T(-u)].
    neg = (-np.arange(m)) % m
    negflat = np.ravel_multi_index(np.meshgrid(neg, neg, neg, indexing="ij"), (m, m, m)).ravel()
    th = 0.5 * (1 - 1j) * tf + 0.5 * (1 + 1j) * tf[:, negflat]
    return th * plan.scale


def _real_operator(plan: ProjectionPlan, pts: slice) -> np.ndarray:
    """Real (m^3, 2 * s * p) operator: [Re of all slabs, Im of all slabs], float32.

    Built a few hundred slice points at a time, so its complex128 temporaries stay small.
    """
    idx = np.arange(plan.n_points)[pts]
    ranges = plan.slab_ranges()
    ns, npts, m3 = len(ranges), len(idx), plan.m**3
    out = np.empty((m3, 2, ns, npts), dtype=np.float32)
    step = max(1, (8 << 20) // (16 * m3))
    for s0 in range(0, npts, step):
        part = slice(int(idx[s0]), int(idx[min(npts, s0 + step) - 1]) + 1)
        for j, sl in enumerate(ranges):
            o = _operator_chunk(plan, part, sl)  # (p, m^3) complex
            out[:, 0, j, s0 : s0 + o.shape[0]] = o.real.T
            out[:, 1, j, s0 : s0 + o.shape[0]] = o.imag.T
    return out.reshape(m3, 2 * ns * npts)


def _slice_exact(plan: ProjectionPlan, h: np.ndarray) -> np.ndarray:
    """Slice values for all subcubes and slabs, complex64 (B, slabs, S_r, S_c//2+1)."""
    B = h.shape[0]
    m3 = plan.m**3
    npts = plan.n_points
    ns = len(plan.slab_ranges())
    flat = h.reshape(B, m3).astype(np.float32, copy=False)
    width = 2 * ns * npts
    if m3 * width * 4 <= OPERATOR_BYTES:
        if plan._operator is None:
            plan._operator = _real_operator(plan, slice(None))
        y = flat @ plan._operator
    else:  # large subcubes: build the operator in chunks of slice points, never all of it
        per = max(1, OPERATOR_BYTES // (m3 * 2 * ns * 4 * 4))
        y = np.empty((B, width), dtype=np.float32)
        for s0 in range(0, npts, per):
            e0 = min(npts, s0 + per)
            part = (flat @ _real_operator(plan, slice(s0, e0))).reshape(B, 2, ns, e0 - s0)
            y.reshape(B, 2, ns, npts)[:, :, :, s0:e0] = part
    y = y.reshape(B, 2, ns, npts)
    out = (y[:, 0] + 1j * y[:, 1]).astype(np.complex64)
    return out.reshape(B, ns, plan.k_points.shape[0], plan.k_points.shape[1])


def _slice_trilinear(plan: ProjectionPlan, h: np.ndarray) -> np.ndarray:
    """The paper's scheme: trilinear interpolation in the zero-padded spectrum."""
    B, m = h.shape[0], plan.m
    P = plan.size[0]
    f = hartley.idht3(h)  # the batch's subcubes; never the volume
    if plan.overlap:
        own = np.zeros((m, m, m), dtype=bool)
        own[1:-1, 1:-1, 1:-1] = True
        f = np.where(own, f, 0.0)
    # Centre the subcube on the origin of the P-periodic window: trilinear interpolation in
    # frequency multiplies space by a sinc^2 window centred there, so centring keeps that
    # apodization symmetric and smallest over the subcube; the shift is undone exactly
    # below by a phase at the (continuous) slice points.
    c = m // 2
    fp = np.zeros((B, P, P, P), dtype=np.complex128)
    fp[:, :m, :m, :m] = f
    fp = np.roll(fp, (-c, -c, -c), axis=(1, 2, 3))
    spec = np.fft.fftn(fp, axes=(1, 2, 3)).reshape(B, -1)  # DTFT at k = j / P
    kp = plan.k_points.reshape(-1, 3)
    g = kp * P
    base = np.floor(g)
    frac = g - base
    base = base.astype(np.int64)
    out = np.zeros((B, g.shape[0]), dtype=np.complex128)
    for corner in range(8):
        off = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        idx = (base + off) % P
        w = np.prod(np.where(off == 1, frac, 1.0 - frac), axis=1)
        flat = (idx[:, 0] * P + idx[:, 1]) * P + idx[:, 2]
        out += spec[:, flat] * w
    out *= np.exp(-2j * np.pi * kp.sum(axis=1) * c)[None, :]
    out *= plan.scale
    return out.astype(np.complex64).reshape(B, 1, plan.k_points.shape[0], plan.k_points.shape[1])


def separable_axes(plan: ProjectionPlan) -> tuple[int, int, int] | None:
    """Index axes ``(a, r, c)`` when the slice factorises, else ``None``.

    The slice is separable when the image columns step along one index axis ``c`` and the
    rows along another ``r`` (``k_c`` depends on the column frequency only, ``k_r`` on the
    row frequency only), whatever the shear along the third axis ``a``: the base plane of
    :mod:`core.render.shear_warp` and the axis-aligned views.  Exact scheme, any oversampling.
    """
    if plan.scheme != "exact":
        return None
    k = plan.k_points
    a = plan.slab_axis
    for r, c in ((x, y) for x in range(3) for y in range(3) if len({a, x, y}) == 3):
        if np.ptp(k[:, :, c], axis=0).max() <= 1e-12 and np.ptp(k[:, :, r], axis=1).max() <= 1e-12:
            return a, r, c
    return None


def fused_layers(plan: ProjectionPlan) -> bool:
    """Whether :func:`project_blocks` projects a base-plane layer (one shared sub-pixel
    phase) on the fused path (:func:`_project_fused_real`), which reads the spectra with
    the subcube index innermost: the layer loop then asks for (m, m, m, B) memory."""
    axes = separable_axes(plan)
    return axes is not None and _separable(plan, axes)["band"] is None


def _separable(plan: ProjectionPlan, axes: tuple[int, int, int]) -> dict:
    """:func:`_separable_ops` of the plan, made on first use and cached on it."""
    if plan._separable is None:
        plan._separable = _separable_ops(plan, axes)
    return plan._separable


def _separable_ops(plan: ProjectionPlan, axes: tuple[int, int, int]) -> dict:
    """View constants of the separable slice (cached on the plan).

    With ``k = (k_a, k_r, k_c)``, ``k_r = k_r(w_r)``, ``k_c = k_c(w_c)`` and the shear
    ``k_a = alpha(w_c) + beta(w_r)``, the Dirichlet factor along ``a`` splits over its own
    voxels ``x``: ``D(k_a, u) = sum_x e^{2 pi i u x / m} e^{-2 pi i alpha (x - ov)}
    e^{-2 pi i beta (x - ov)}``.  So the slice is an inverse DFT along ``a`` (each voxel
    plane's 2-D spectrum), a column and a row Dirichlet factor per plane (the plane's shift
    by the shear, a phase), and a sum over the planes of each depth slab.  Slice weights
    that are a product of a column and a row factor (the ``bilinear`` kernel, the voxel
    band of an axis-aligned view) are folded into the two Dirichlet factors (``band`` is
    then None); others (``tent``) stay a (w_c, w_r) array applied to the summed slabs.
    """
    a, r, c = axes
    m, ov, n = plan.m, plan.overlap, plan.n
    k = plan.k_points
    xs = np.arange(ov, ov + n)
    Ea = plane_idft(m, ov, n)  # (u_a, x)
    alpha = k[0, :, a]
    beta = k[:, 0, a] - k[0, 0, a]
    wc, wr = np.ones(k.shape[1]), np.ones(k.shape[0])
    band = None
    if plan.band is not None and (plan.band.dtype != bool or not plan.band.all()):
        b = np.asarray(plan.band, np.float64)
        if b[0, 0] > 0 and np.allclose(b, np.outer(b[:, 0], b[0, :]) / b[0, 0], rtol=0, atol=1e-7):
            wc, wr = b[0, :] / b[0, 0], b[:, 0]  # separable: (w_c) x (w_r)
        else:
            band = np.ascontiguousarray(plan.band.T).astype(np.float32)  # (w_c, w_r)
    Dc = _dirichlet(k[0, :, c], m, ov, ov, n) * (plan.scale * wc)[:, None]  # (w_c, u_c)
    Dr = _dirichlet(k[:, 0, r], m, ov, ov, n) * wr[:, None]  # (w_r, u_r)
    shift_c = np.exp(-2j * np.pi * np.outer(xs - ov, alpha))  # (x, w_c)
    shift_r = np.exp(-2j * np.pi * np.outer(xs - ov, beta))  # (x, w_r)
    Dcx = (Dc.T[None] * shift_c[:, None, :]).astype(np.complex64)  # (x, u_c, w_c)
    Drx = (Dr.T[None] * shift_r[:, None, :]).astype(np.complex64)  # (x, u_r, w_r)
    # From voxel values (blocks without overlap) the Dirichlet factor is a plain phase:
    # sum_u e^{-2 pi i u y / m} / m * D(kappa, u) = e^{-2 pi i kappa (y - ov)} at voxel y, so
    # the column factor meets the real planes directly (re, im interleaved: one real product).
    Ec = np.exp(-2j * np.pi * np.outer(xs - ov, k[0, :, c])) * (plan.scale * wc)  # (y_c, w_c)
    Ecx = (Ec[None] * shift_c[:, None, :]).astype(np.complex64)  # (x, y_c, w_c)
    Ecx_ri = np.ascontiguousarray(Ecx.view(np.float32).reshape(n, n, -1))  # (x, y_c, 2 w_c)
    Er = np.exp(-2j * np.pi * np.outer(xs - ov, k[:, 0, r])) * wr  # (y_r, w_r)
    Erx = (Er[None] * shift_r[:, None, :]).astype(np.complex64)  # (x, y_r, w_r)
    EaT = plane_idft_rows(m, ov, n)
    return {
        "Ea": Ea, "EaT": EaT, "Dcx": Dcx, "Drx": Drx, "band": band, "Ecx_ri": Ecx_ri,
        "Erx": Erx,
    }  # fmt: skip


def dft_from_dht(h: np.ndarray, order: tuple[int, int, int]) -> np.ndarray:
    """DFT coefficients of stored DHT spectra (B, m, m, m), complex64 with the index axes
    permuted to ``order`` (contiguous).

    Eq. 1 normalisation: ``F(u) = (H(u) + H(-u)) / 2 - i (H(u) - H(-u)) / 2``, so that
    ``f(x) = sum_u F(u) exp(2 pi i u . x / m)`` is the subcube's voxels.
    """
    B, m = h.shape[0], h.shape[1]
    flat = h.reshape(B, m**3).astype(np.float32, copy=False)
    hn = np.take(flat, _neg_index(m), axis=1)
    F = np.empty(flat.shape, np.complex64)
    F.real = flat + hn
    F.imag = hn - flat
    F *= 0.5
    axes = (0, *(1 + a for a in order))
    return np.ascontiguousarray(F.reshape(B, m, m, m).transpose(axes))


def _row_matrix(S: int, o: int = 1, p: float = 0.0) -> np.ndarray:
    """Inverse DFT along rows with decimation, complex64 (o S, S): frequencies
    ``fftfreq(o S)`` to the samples ``o j + o p`` of the ``o`` times finer grid, scaled by
    ``o / (o S)`` (one ``o`` of the decimation's ``o^2``)."""
    w = np.fft.fftfreq(o * S)
    y = o * (np.arange(S) + p)
    return (np.exp(2j * np.pi * np.outer(w, y)) / S).astype(np.complex64)


def _column_matrix(S: int, o: int = 1, p: float = 0.0) -> np.ndarray:
    """Inverse real DFT along columns from the Hermitian half ``rfftfreq(o S)``, with
    decimation: float32 (2 (o S // 2 + 1), S), re and im rows interleaved (a complex
    array viewed as float32 meets it in one real product), scaled by ``o / (o S)``."""
    Sf = o * S
    w = np.fft.rfftfreq(Sf)
    x = o * np.arange(S)
    weight = np.where(np.arange(len(w)) == 0, 1.0, 2.0) / S  # Hermitian half, o / Sf
    C = weight[:, None] * np.exp(2j * np.pi * np.outer(w, x + o * p))
    if Sf % 2 == 0:  # the Nyquist bin: counted once, its imaginary part dropped after the ramp
        C[-1] = np.exp(1j * np.pi * o * p) * np.cos(np.pi * x) / S
    Cint = np.empty((2 * len(w), S), np.float32)
    Cint[0::2] = C.real
    Cint[1::2] = -C.imag
    return Cint


def _columns_to_image(Y: np.ndarray, Cint: np.ndarray) -> np.ndarray:
    """Real images (B, slabs, S_r, S_c) from ``Y`` (B, slabs, w_c, S_r): rows already in
    space, columns a Hermitian half spectrum, by :func:`_column_matrix` ``Cint``."""
    B, ns, Sc2, S_r = Y.shape
    Yt = np.ascontiguousarray(Y.transpose(0, 1, 3, 2))  # (b, j, y, w_c)
    img = Yt.view(np.float32).reshape(-1, 2 * Sc2) @ Cint
    return img.reshape(B, ns, S_r, Cint.shape[1])


def inverse_dft_half(
    g: np.ndarray, S_r: int, S_c: int, p_c: float = 0.0, p_r: float = 0.0, decimate: int = 1
):
    """Real images (B, slabs, S_r, S_c) float32 from half spectra ``g`` (B, slabs,
    S_c//2+1, S_r) -- column frequency first -- sampled at ``j + p`` (a ramp shared by the
    batch).  Equals ``irfft2`` of the ramped spectrum as two matrix products.  With
    ``decimate = o``, ``g`` spans the ``o`` times finer grid (o S_c // 2 + 1, o S_r) and
    only every ``o``-th sample is computed, times ``o^2`` (the sums are kept)."""
    B, ns, Sc2, Pr = g.shape
    o = int(decimate)
    Y = (g.reshape(-1, Pr) @ _row_matrix(S_r, o, p_r)).reshape(B, ns, Sc2, S_r)
    return _columns_to_image(Y, _column_matrix(S_c, o, p_c))


def plane_idft_rows(m: int, overlap: int, n: int) -> np.ndarray:
    """The real operator :func:`_plane_spectra_rows` multiplies, float32 (2 n, m): for each
    own plane ``x`` the rows ``(Re E + Im E) / 2`` and ``(Im E - Re E) / 2`` of
    :func:`plane_idft`'s ``E`` (its ``s`` and ``t``)."""
    Ea = plane_idft(m, overlap, n)
    s, t = (Ea.real + Ea.imag).T, (Ea.imag - Ea.real).T
    return (np.stack([s, t], axis=1).reshape(-1, m) / 2).astype(np.float32)


def plane_idft(m: int, overlap: int, n: int) -> np.ndarray:
    """``E[u, x] = exp(2 pi i u x / m)`` for the own voxel planes ``x = overlap ..
    overlap + n - 1``, complex64 (m, n): right-multiplied onto DFT coefficients along one
    axis, it gives each own plane's 2-D spectrum (Eq. 1 normalisation)."""
    x = np.arange(overlap, overlap + n)
    return np.exp(2j * np.pi * np.outer(np.arange(m), x) / m).astype(np.complex64)


def _neg_index(m: int) -> np.ndarray:
    """Flat index of ``-u`` (mod m) for every flat ``u`` of an m^3 block."""
    neg = (-np.arange(m)) % m
    return np.ravel_multi_index(np.meshgrid(neg, neg, neg, indexing="ij"), (m, m, m)).ravel()


def _voxel_planes(plan: ProjectionPlan, h: np.ndarray, order: tuple[int, ...]) -> np.ndarray:
    """Voxel blocks ``h`` (B, n, n, n) of blocks without overlap (coarse levels), float32,
    transposed to ``order`` (the own voxel plane axis first) and flattened to (n, -1, n)
    for the column factor's product."""
    n = plan.n
    if plan.overlap or h.shape[1] != n:
        raise CvrSettingsError("voxel blocks are projected without overlap, (B, n, n, n)")
    planes = np.ascontiguousarray(np.asarray(h, np.float32).transpose(order))
    return planes.reshape(n, -1, n)


def _shared_phase(phi: np.ndarray) -> bool:
    """Whether a non-empty batch's sub-pixel offsets ``phi`` (B, 2) are one (a layer on the
    base plane), so their ramp folds into the inverse DFT's matrices."""
    return phi.shape[0] > 0 and np.ptp(phi, axis=0).max() <= 1e-9


def _plane_columns(
    plan: ProjectionPlan, h: np.ndarray, axes: tuple[int, int, int], voxels: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """The first half of the separable slice (:func:`_separable_ops`): every own voxel
    plane's spectrum times its column Dirichlet factor, complex64 (B, S_c//2+1, n, u_r)
    (column frequency, plane, row frequency -- or row voxel with ``voxels``), and the row
    factors (n, u_r, S_r) that finish it."""
    ops = _separable(plan, axes)
    a, r, c = axes
    B, m, n = h.shape[0], plan.m, plan.n
    Sc2 = plan.k_points.shape[1]  # the slice's grid (oversampled: o times the window)
    if voxels:  # voxel values: real planes, plain phases (_separable_ops)
        planes = _voxel_planes(plan, h, (1 + a, 0, 1 + r, 1 + c))  # (x, b, y_r, y_c)
        R2 = np.matmul(planes, ops["Ecx_ri"]).view(np.complex64)  # (x, (b, y_r), w_c)
        Kr, m = ops["Erx"], n
    else:
        F = dft_from_dht(h, (r, c, a))
        # inverse DFT along a: the 2-D spectrum of each own voxel plane x
        R1 = F.reshape(-1, m) @ ops["Ea"]  # ((b, u_r, u_c), x)
        R1 = R1.reshape(B, m, m, n).transpose(3, 0, 1, 2)
        R1 = np.ascontiguousarray(R1).reshape(n, B * m, m)
        R2 = np.matmul(R1, ops["Dcx"])  # (x, (b, u_r), w_c)
        Kr = ops["Drx"]
    R2 = np.ascontiguousarray(R2.reshape(n, B, m, Sc2).transpose(1, 3, 0, 2))  # (b, w_c, x, u_r)
    return R2, Kr


def _slice_separable(
    plan: ProjectionPlan, h: np.ndarray, axes: tuple[int, int, int], voxels: bool = False
):
    """Slice values of every depth slab, complex64 (B, slabs, S_c//2+1, S_r) -- note the
    transposed (column frequency, row frequency) layout -- by :func:`_separable_ops`.

    Same values as :func:`_slice_exact` (measured 2e-7 relative), in a few small matrix
    products whose cost does not grow with the number of slabs.  With ``voxels`` the
    blocks ``h`` are voxel values (B, n, n, n) of blocks without overlap, which meet the
    slice's phases directly (no transform).  Separable slice weights are already in the
    two factors; others are applied here.
    """
    R2, Kr = _plane_columns(plan, h, axes, voxels)
    B, Sc2 = R2.shape[:2]
    S_r = plan.k_points.shape[0]
    ranges = plan.slab_ranges()
    out = np.empty((B, len(ranges), Sc2, S_r), np.complex64)
    for j, (lo, hi) in enumerate(ranges):
        K = Kr[lo:hi].reshape(-1, S_r)
        out[:, j] = (R2[:, :, lo:hi, :].reshape(B * Sc2, -1) @ K).reshape(B, Sc2, S_r)
    band = plan._separable["band"]
    if band is not None:
        out *= band
    return out


def _plane_ops(plan: ProjectionPlan) -> dict:
    """View constants of :func:`_slice_planes` (cached on the plan)."""
    m, ov, n = plan.m, plan.overlap, plan.n
    a = plan.slab_axis
    b, c = (x for x in range(3) if x != a)
    k = plan.k_points.reshape(-1, 3)
    xs = np.arange(ov, ov + n)
    Ea = plane_idft(m, ov, n)  # (u_a, x)
    Db = _dirichlet(k[:, b], m, ov, ov, n)  # (P, u_b)
    Dc = _dirichlet(k[:, c], m, ov, ov, n) * plan.scale  # (P, u_c)
    if plan.band is not None and (plan.band.dtype != bool or not plan.band.all()):
        Dc = Dc * plan.band.reshape(-1, 1)
    O2 = (Db[:, :, None] * Dc[:, None, :]).reshape(len(k), m * m).T.astype(np.complex64)
    shift = np.exp(-2j * np.pi * np.outer(xs - ov, k[:, a])).astype(np.complex64)  # (x, P)
    return {"axes": (a, b, c), "Ea": Ea, "O2": np.ascontiguousarray(O2), "shift": shift}


def _slice_planes(plan: ProjectionPlan, h: np.ndarray) -> np.ndarray:
    """Slice values of every depth slab for any affine view, complex64
    (B, slabs, S_r, S_c//2+1) -- the values of :func:`_slice_exact`.

    The Dirichlet factor along the slab axis ``a`` splits over the subcube's own voxel
    planes ``x`` (as in :func:`_separable_ops`), so after an inverse DFT along ``a`` each
    plane's 2-D spectrum meets one small operator shared by all planes (the product of the
    other two Dirichlet factors, ``m^2`` by the slice points) and a per-plane phase; the
    slabs are sums over their planes.  The view operator is ``m`` times smaller than the
    dense one, so a view costs little to set up (pinhole cameras need one per tile).
    """
    if plan._planes is None:
        plan._planes = _plane_ops(plan)
    ops = plan._planes
    a, b, c = ops["axes"]
    B, m, n = h.shape[0], plan.m, plan.n
    F = dft_from_dht(h, (b, c, a))
    R1 = (F.reshape(-1, m) @ ops["Ea"]).reshape(B, m * m, n)  # ((b, u_b u_c), x)
    R1 = np.ascontiguousarray(R1.transpose(0, 2, 1)).reshape(B * n, m * m)
    R = (R1 @ ops["O2"]).reshape(B, n, -1)  # (b, x, P)
    ranges = plan.slab_ranges()
    out = np.empty((B, len(ranges), R.shape[2]), np.complex64)
    for j, (lo, hi) in enumerate(ranges):
        out[:, j] = np.einsum("bxp,xp->bp", R[:, lo:hi], ops["shift"][lo:hi])
    return out.reshape(B, len(ranges), plan.k_points.shape[0], plan.k_points.shape[1])


def _inverse_dft(plan: ProjectionPlan, g: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Real images (B, slabs, S_r, S_c) float32 from half spectra ``g`` (B, slabs, S_c//2+1,
    S_r) in the layout of :func:`_slice_separable`, with the sub-pixel ramp of offsets
    ``phi`` (B, 2: column, row): :func:`inverse_dft_half`.  A ramp shared by the whole batch
    (the base plane puts every subcube of a layer at the same phase) is folded into its
    matrices; otherwise each spectrum is ramped first.  With oversampling ``o`` the spectra
    span the ``o`` times finer grid and only the pixel centres are computed (``o^2`` keeps
    the sums).
    """
    S_r, S_c = plan.size
    o = plan.oversample
    if _shared_phase(phi):
        return inverse_dft_half(g, S_r, S_c, phi[0, 0], phi[0, 1], decimate=o)
    w_c = np.fft.rfftfreq(o * S_c) * o
    w_r = np.fft.fftfreq(o * S_r) * o
    ramp_c = np.exp(2j * np.pi * np.outer(phi[:, 0], w_c)).astype(np.complex64)
    ramp_r = np.exp(2j * np.pi * np.outer(phi[:, 1], w_r)).astype(np.complex64)
    g = g * ramp_c[:, None, :, None]
    g *= ramp_r[:, None, None, :]
    return inverse_dft_half(g, S_r, S_c, decimate=o)


def _project_separable(
    plan: ProjectionPlan, h: np.ndarray, axes: tuple[int, int, int], voxels: bool,
    phi: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """Projection images (B, slabs, S_r, S_c) float32 on the separable path.

    When the slice weights are separable (:func:`_separable_ops`) and the batch shares one
    sub-pixel phase (a layer on the base plane), :func:`_project_fused`; otherwise
    :func:`_slice_separable` then :func:`_inverse_dft`.
    """
    if _separable(plan, axes)["band"] is not None or not _shared_phase(phi):
        return _inverse_dft(plan, _slice_separable(plan, h, axes, voxels), phi)
    return _project_fused(plan, h, axes, voxels, phi[0])


def _plane_spectra_rows(h: np.ndarray, axes: tuple[int, int, int], EaT: np.ndarray):
    """Each own voxel plane's 2-D DFT from stored DHT spectra ``h`` (B, m, m, m), complex64
    in the layout (x, u_r, b, u_c) that the pinhole projector
    (:class:`core.render.perspective_shear_warp._Projector`) multiplies without copies.

    The inverse DFT along ``a`` of the DFT ``F = ((H + H^-) - i (H - H^-)) / 2`` (Eq. 1;
    ``H^-(u) = H(-u)``) needs no complex arithmetic: for real ``H`` and ``E = e^{2 pi i u
    x / m}``, ``H^- E`` along ``a`` is ``conj(P)`` at ``(-u_r, -u_c)``, ``P = H E``, so with
    ``s = Re P + Im P`` and ``t = Im P - Re P`` the plane spectra are ``(s + s^-) / 2 + i
    (t - t^-) / 2``: one real product ``[S; T]^T H`` (``EaT`` of :func:`plane_idft_rows`,
    whose rows give ``s / 2`` and ``t / 2`` directly) and the even and odd parts of ``s``
    and ``t`` over ``(u_r, u_c)``.
    """
    a, r, c = axes
    B, m = h.shape[0], h.shape[1]
    n = EaT.shape[0] // 2
    hT = np.ascontiguousarray(np.asarray(h, np.float32).transpose(1 + a, 1 + r, 1 + c, 0))
    st = (EaT @ hT.reshape(m, -1)).reshape(n, 2, m, m, B)  # (x, s/t, u_r, u_c, b), halved
    R1 = np.empty((n, m, B, m), np.complex64)
    out = (R1.real.transpose(0, 1, 3, 2), R1.imag.transpose(0, 1, 3, 2))  # (x, u_r, u_c, b)
    for k, op in ((0, np.add), (1, np.subtract)):
        _with_reversed(op, st[:, k], out[k], (1, 2))
    return R1


def _project_fused(
    plan: ProjectionPlan, h: np.ndarray, axes: tuple[int, int, int], voxels: bool,
    phi: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """:func:`_project_separable` for separable weights and one sub-pixel phase ``phi``
    (column, row) shared by the batch.

    DHT spectra go through :func:`_project_fused_real`.  Voxel blocks (coarse levels,
    ``voxels``): the row factor of each plane and the inverse DFT along rows are one matrix
    ``(x, y_r) -> y_r'``, built once per batch, so the row spectrum is never formed; the
    layouts are chosen so that every step is one matrix product on contiguous data:
    planes (x, y_r, b, y_c) -> times the column factor (x, y_r, b, w_c) -> per slab, the
    rows (y_r', b, w_c) -> the column inverse DFT (y_r', b, y_c').  Returns a (B, slabs,
    S_r, S_c) view of that last layout.
    """
    if not voxels:
        return _project_fused_real(plan, h, axes, phi)
    ops = plan._separable
    a, r, c = axes
    B, n = h.shape[0], plan.n
    S_r, S_c = plan.size
    o = plan.oversample
    Sc2 = plan.k_points.shape[1]
    # voxel values: real planes, plain phases (_separable_ops)
    planes = _voxel_planes(plan, h, (1 + a, 1 + r, 0, 1 + c))  # (x, y_r, b, y_c)
    R2 = np.matmul(planes, ops["Ecx_ri"]).view(np.complex64)  # (x, (y_r, b), w_c)
    Kr, mr = ops["Erx"], n
    K = (Kr.reshape(-1, Kr.shape[2]) @ _row_matrix(S_r, o, phi[1])).reshape(n, mr, S_r)
    R2 = R2.reshape(n, mr, B * Sc2)
    Cint = _column_matrix(S_c, o, phi[0])
    ranges = plan.slab_ranges()
    img = np.empty((len(ranges), S_r, B, S_c), np.float32)
    for j, (lo, hi) in enumerate(ranges):
        KT = np.ascontiguousarray(K[lo:hi].reshape(-1, S_r).T)  # (y_r, (x, u_r))
        Y = KT @ R2[lo:hi].reshape(-1, B * Sc2)  # (y_r, (b, w_c))
        img[j] = (Y.view(np.float32).reshape(S_r * B, 2 * Sc2) @ Cint).reshape(S_r, B, S_c)
    return img.transpose(2, 0, 1, 3)


#: u -> -u (mod m) keeps 0 and reverses 1..m-1: the two blocks of one axis, as views
_NEG_BLOCKS = ((slice(0, 1), slice(0, 1)), (slice(1, None), slice(None, 0, -1)))


def _with_reversed(op: np.ufunc, x: np.ndarray, out: np.ndarray, axes: tuple[int, int]) -> None:
    """``out = op(x, x^-)`` with ``x^-`` the reversal ``(u, v) -> (-u, -v)`` (mod m) over
    two axes of ``x``: four blocks of views per axis pair, no gather."""
    for u, nu in _NEG_BLOCKS:
        for v, nv in _NEG_BLOCKS:
            here, there = [slice(None)] * x.ndim, [slice(None)] * x.ndim
            here[axes[0]], here[axes[1]] = u, v
            there[axes[0]], there[axes[1]] = nu, nv
            op(x[tuple(here)], x[tuple(there)], out=out[tuple(here)])


def _real_form(z: np.ndarray, out_axis: int, in_axis: int) -> np.ndarray:
    """The real operator of the complex ``z`` acting on split (re, im) parts, float32:
    ``[[Re z, -Im z], [Im z, Re z]]`` with its (re/im out) and (re/im in) axes of length 2
    inserted at ``out_axis`` and ``in_axis`` of the result (``out_axis < in_axis``)."""
    blocks = np.empty((2, 2, *z.shape), np.float32)
    blocks[0, 0], blocks[0, 1] = z.real, -z.imag
    blocks[1, 0], blocks[1, 1] = z.imag, z.real
    return np.ascontiguousarray(np.moveaxis(blocks, (0, 1), (out_axis, in_axis)))


def _fused_real_ops(plan: ProjectionPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constants of :func:`_project_fused_real` (cached on the plan's separable ops): the
    ``s`` and ``t`` rows of :func:`plane_idft_rows` (x, u_a) and the column factor as one
    real operator (x, 1, (re/im out, w_c), (re/im in, u_c)) acting on split parts."""
    ops = plan._separable
    if "real" not in ops:
        n, m = plan.n, plan.m
        Sc2 = plan.k_points.shape[1]
        EaT, Dcx = ops["EaT"], ops["Dcx"]  # (x s/t, u_a), (x, u_c, w_c)
        op = _real_form(Dcx.transpose(0, 2, 1), 1, 3)  # (x, re/im, w_c, re/im, u_c)
        ops["real"] = (
            np.ascontiguousarray(EaT[0::2]), np.ascontiguousarray(EaT[1::2]),
            op.reshape(n, 1, 2 * Sc2, 2 * m),
        )  # fmt: skip
    return ops["real"]


def _project_fused_real(
    plan: ProjectionPlan, h: np.ndarray, axes: tuple[int, int, int], phi: np.ndarray
) -> np.ndarray:
    """The fused projection of DHT spectra ``h`` (B, m, m, m; fastest from (m, m, m, B)
    memory, :func:`core.codec.render_spectra`'s ``batch_last``) in real arithmetic with
    the subcubes innermost, so that every step is one matrix product whose columns run over
    the batch; returns a (B, slabs, S_r, S_c) view of (slab, S_r, S_c, B) memory.

    The plane spectra (:func:`_plane_spectra_rows`) are ``Re = S (H + H^-)`` and ``Im = T
    (H - H^-)`` with ``^-`` the reversal ``(u_r, u_c) -> (-u_r, -u_c)``, made on the input
    (which the layout puts in whole runs of B) instead of the planes; then the column factor
    (x, u_r, re/im, u_c) -> (x, u_r, re/im, w_c) as one real product of the split parts,
    per slab the rows (the row factor and the row inverse DFT of :func:`_project_fused`,
    as a real operator of the re/im parts) -> (y_r, re/im, w_c), and the column inverse
    DFT -> (y_r, y_c).  The same values as the complex form to float32 rounding, in less
    time: real products over contiguous batch columns instead of complex ones.
    """
    S, T, op = _fused_real_ops(plan)
    a, r, c = axes
    B, m, n = h.shape[0], plan.m, plan.n
    S_r, S_c = plan.size
    o = plan.oversample
    Sc2 = plan.k_points.shape[1]
    hm = np.asarray(h, np.float32).transpose(1 + r, 1 + a, 1 + c, 0)  # (u_r, u_a, u_c, b)
    sym = np.empty((2, m, m, m, B), np.float32)  # H + H^-, H - H^-: (u_r, u_a, u_c, b)
    for k, fn in ((0, np.add), (1, np.subtract)):
        _with_reversed(fn, hm, sym[k], (0, 2))
    R1 = np.empty((n, m, 2, m * B), np.float32)  # (x, u_r, re/im, (u_c, b))
    np.matmul(S, sym[0].reshape(m, m, m * B), out=R1[:, :, 0].transpose(1, 0, 2))
    np.matmul(T, sym[1].reshape(m, m, m * B), out=R1[:, :, 1].transpose(1, 0, 2))
    R2 = np.matmul(op, R1.reshape(n, m, 2 * m, B))  # (x, u_r, (re/im, w_c), b)
    ops = plan._separable
    Drx = ops["Drx"]  # (x, u_r, w_r)
    K = (Drx.reshape(-1, Drx.shape[2]) @ _row_matrix(S_r, o, phi[1])).reshape(n, m, S_r)
    KB = _real_form(K.transpose(2, 0, 1), 1, 4)  # (y_r, re/im out, x, u_r, re/im in)
    Cint = _column_matrix(S_c, o, phi[0])  # rows (w_c, re/im)
    CT = np.ascontiguousarray(np.concatenate([Cint[0::2], Cint[1::2]]).T)  # (y_c, (re/im, w_c))
    ranges = plan.slab_ranges()
    Y = np.empty((len(ranges), S_r, 2 * Sc2, B), np.float32)
    for j, (lo, hi) in enumerate(ranges):
        Kj = np.ascontiguousarray(KB[:, :, lo:hi]).reshape(2 * S_r, -1)
        np.matmul(Kj, R2[lo:hi].reshape(-1, Sc2 * B), out=Y[j].reshape(2 * S_r, Sc2 * B))
    return np.matmul(CT, Y).transpose(3, 0, 1, 2)  # (slab, y_r, y_c, b) memory


def window_starts(plan: ProjectionPlan, own_origin_px: np.ndarray) -> np.ndarray:
    """First pixel (column, row) of each subcube's window, int64 (B, 2).

    ``own_origin_px`` (B, 2) is where each subcube's first own voxel projects, in continuous
    pixel coordinates (centre of pixel c at c + 1/2).
    """
    return np.ceil(np.asarray(own_origin_px, np.float64) + plan.lo - 0.5).astype(np.int64)


def project_blocks(
    plan: ProjectionPlan,
    spectra: np.ndarray,
    local_origins: np.ndarray,
    with_coverage: bool = False,
    own_origin_px: np.ndarray | None = None,
    voxels: bool = False,
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Projection images of a batch of subcubes on the view's pixel grid.

    Parameters
    ----------
    plan : ProjectionPlan
    spectra : ndarray, float, shape (B, m, m, m)
        DHT coefficients (Eq. 12) of the stored subcubes, in units of normalized density;
        with ``voxels``, the voxel values of blocks without overlap (coarse super-blocks,
        :mod:`core.render.lod`), projected on the separable path only.
    local_origins : ndarray, shape (B, 3)
        Array-index position of each stored subcube's local voxel (0, 0, 0).
    own_origin_px : ndarray, shape (B, 2), optional
        Continuous pixel coordinates (centre of pixel c at c + 1/2) where each subcube's first
        own voxel projects; default: through the plan's affine view.  Perspective rendering
        passes the per-subcube linearisation of the camera here.

    Returns
    -------
    images : ndarray, float32, shape (B, slabs, S_r, S_c)
        Line integrals (density x voxels) through each subcube's own voxels (each depth
        slab's, front to back), sampled at the centres of the pixels of its window.  Not
        necessarily C-contiguous (the fused separable path returns a view).
    starts : ndarray, int64, shape (B, 2)
        Image (column, row) of each window's first pixel.
    coverage : ndarray, float32, shape (B, slabs, S_r, S_c), only with ``with_coverage``
        The same projection of each subcube's indicator (1 on its own voxels): the
        path length (voxels) through the subcube *in the same band-limited model* as
        ``images``, so ``images / coverage`` is the mean density along each ray
        segment, consistent even where band limiting spreads a subcube's mass past its
        geometric footprint (Eq. 26's ``n``).
    """
    q = _own_origin_pixels(plan, local_origins, own_origin_px)
    starts = window_starts(plan, q)
    # Sample j of a window sits at pixel centre starts + j + 1/2; relative to the own origin:
    phi = starts + 0.5 - q  # (B, 2) columns, rows
    axes = separable_axes(plan) if not with_coverage else None
    if axes is not None:
        return _project_separable(plan, spectra, axes, voxels, phi), starts
    if voxels:
        raise CvrSettingsError("voxel blocks need a separable view (the base plane)")
    g = _weighted_slice(plan, spectra)
    ramp = _phase_ramp(plan, phi)
    g *= ramp
    S_r, S_c = plan.size
    o = plan.oversample
    img = (o * o) * np.fft.irfft2(g, s=(o * S_r, o * S_c), axes=(2, 3))[:, :, ::o, ::o]
    img = img.astype(np.float32)
    if not with_coverage:
        return img, starts
    cov = (o * o) * np.fft.irfft2(
        _indicator_slice(plan)[None] * ramp, s=(o * S_r, o * S_c), axes=(2, 3)
    )[:, :, ::o, ::o]
    return img, starts, cov.astype(np.float32)


def _own_origin_pixels(
    plan: ProjectionPlan, local_origins: np.ndarray, own_origin_px: np.ndarray | None
) -> np.ndarray:
    """Continuous pixel coordinates (centre at c + 1/2) of each subcube's first own voxel,
    float64 (B, 2): ``own_origin_px`` if given, else through the plan's affine view."""
    T0 = plan.view.pixel_to_index[:3, 3]
    own0 = np.asarray(local_origins, dtype=np.float64) + plan.overlap
    if own_origin_px is None:
        return ((own0 - T0) @ plan.linv.T)[:, :2]
    return np.asarray(own_origin_px, dtype=np.float64)


def _weighted_slice(plan: ProjectionPlan, spectra: np.ndarray) -> np.ndarray:
    """Slice values with the kernel weights applied, complex (B, slabs, S_r, S_c//2+1)."""
    if plan.scheme == "exact" and plan.m >= PLANES_MIN_M:
        return _slice_planes(plan, spectra)  # band weights included
    g = _slice_exact(plan, spectra) if plan.scheme == "exact" else _slice_trilinear(plan, spectra)
    if plan.band is not None and (plan.band.dtype != bool or not plan.band.all()):
        g *= plan.band
    return g


def _phase_ramp(plan: ProjectionPlan, phi: np.ndarray) -> np.ndarray:
    """Per-subcube phase ``exp(2 pi i w . (phi + proj(shift)))``, complex64 (B, 1, S_r, S_c//2+1).

    ``phi`` (B, 2): the window's first sample relative to the own origin (pixels, column/row).
    """
    # The slice was taken for the local origin x = 0 of the stored subcube; the exact
    # scheme sums over own voxels x = overlap.., whose origin `own0` is what `phi` uses,
    # so shift the trilinear one (which kept stored coordinates) by the same overlap.
    S_r, S_c = plan.size
    o = plan.oversample
    w_r = np.fft.fftfreq(o * S_r) * o
    w_c = np.fft.rfftfreq(o * S_c) * o
    if plan.scheme == "exact":
        shift = np.zeros(3)
    else:
        # samples relative to the stored origin = relative to the own origin + overlap
        shift = np.full(3, float(plan.overlap))
    ps = plan.linv[:2] @ shift
    ramp_c = np.exp(2j * np.pi * np.outer(phi[:, 0] + ps[0], w_c)).astype(np.complex64)
    ramp_r = np.exp(2j * np.pi * np.outer(phi[:, 1] + ps[1], w_r)).astype(np.complex64)
    return ramp_r[:, None, :, None] * ramp_c[:, None, None, :]


def _indicator_slice(plan: ProjectionPlan) -> np.ndarray:
    """Slice of the spectrum of a subcube that is 1 on its own voxels (cached per plan)."""
    if getattr(plan, "_indicator", None) is None:
        m, ov, n = plan.m, plan.overlap, plan.n
        one = np.zeros((1, m, m, m))
        one[0, ov : ov + n, ov : ov + n, ov : ov + n] = 1.0
        h = hartley.dht3(one)
        fn = _slice_exact if plan.scheme == "exact" else _slice_trilinear
        ind = fn(plan, h)[0]  # (slabs, S_r, S_c//2+1)
        plan._indicator = ind * plan.band if plan.band is not None else ind
    return plan._indicator
