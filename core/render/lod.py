"""Level of detail: the blocks a layer renderer projects, stored or made coarser.

The renderers project subcube spectra (paper Sec. 3.1).  When the pixels of a view are
several voxels wide, each 8^3 subcube covers only a few pixels, so its projection window is
mostly margin, and the image holds none of the detail the subcube's fine spectrum carries:
the work per subcube stays while the useful output shrinks (a 256^3 phantom at 128^2, 3.6
voxels per pixel, renders slower than ray casting: ``bench_scaling --part image``).  A
*coarse level* ``s`` (a power of two dividing ``n``) instead renders *super-blocks*: each is
``s^3`` neighbouring subcubes, every one of them box-filtered to ``(n/s)^3`` voxels of side
``s`` straight from its DHT coefficients (:func:`box_filter`) and assembled into one ``n^3``
block of voxel values, which the separable projection meets with plain phases
(:func:`core.render.fourier_projection.project_blocks` with ``voxels``).  The layer pipeline
then runs unchanged on ``s^3`` times fewer blocks of the same size, in the index frame of
the coarse voxels (:func:`coarse_view`).  A coarse voxel needs little of a subcube's
spectrum, so interior subcubes are read only up to a zig-zag prefix (:data:`PREFIX_RANKS`:
the entropy decoder stops there, and one real matrix takes the dequantized prefix to the box
means); subcubes crossing the volume's faces are read whole, so that their noise outside the
volume is cropped as :func:`core.codec.render_spectra` does.  Where coarse
levels are used (X-ray, ``fast``) and where not (``balanced`` opacity), and why, is in
``docs/rendering.md`` (measured by ``bench_scaling --part zoom``).

A :class:`BlockSource` is what the layer loop (:mod:`core.render.layers`) needs from either: the
block grid, which blocks are empty, how to entropy-decode a group of blocks and how to turn
decoded blocks into what is projected (normalised density): DHT spectra, or voxel values.
:func:`stored_blocks` is the codec's own subcubes; :func:`coarse_blocks` the super-blocks of
level ``s``.  Neither ever holds more than one batch; neither reconstructs the volume.

Coarse voxel ``y`` (index frame of level ``s``) is the mean of the fine voxels
``s y + [0, s)^3`` (zero outside the volume) and sits at fine index ``s y + (s - 1) / 2``.
Its values carry the factor ``s`` (:attr:`BlockSource.scale`): projected sums are line
integrals in fine-voxel units, as the opacity of Eqs. 24-28 needs, when path lengths are
measured in fine voxels too.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from .. import codec
from ..codec import zigzag
from ..errors import CvrSettingsError
from .camera import View

__all__ = [
    "BlockSource",
    "stored_blocks",
    "coarse_blocks",
    "coarse_view",
    "coarse_slabs",
    "choose_level",
    "prefix_length",
    "CHILD_VALUES",
    "PREFIX_RANKS",
]

#: Child coefficients dequantized per batch of super-blocks (float32: 16 MiB).
CHILD_VALUES = 1 << 22


@dataclass(frozen=True)
class BlockSource:
    """The blocks one render projects (module docstring).

    Attributes
    ----------
    n, overlap : int
        Owned block side and stored overlap; stored side ``m = n + 2 overlap``.
    shape : (3,) ints
        Volume shape in this source's voxels.
    grid : (3,) ints
        Blocks per axis.
    empty : ndarray of bool, (prod(grid),)
        Blocks with no content (never decoded).
    scale : int
        Fine voxels per voxel of this source (1: the stored subcubes).
    values_per_block : int
        Coefficients entropy-decoded per non-empty block (sizes decode groups).
    max_batch : int
        Most blocks per :meth:`spectra` call (bounds its temporaries).
    voxels : bool
        :meth:`spectra` gives voxel values (B, n, n, n), not DHT coefficients.
    """

    n: int
    overlap: int
    shape: tuple[int, int, int]
    grid: tuple[int, int, int]
    empty: np.ndarray
    scale: int
    values_per_block: int
    max_batch: int
    voxels: bool
    _decode: Callable[[np.ndarray], object]
    _spectra: Callable[[np.ndarray, object, np.ndarray], np.ndarray]

    @property
    def m(self) -> int:
        return self.n + 2 * self.overlap

    @cached_property
    def block_ids(self) -> np.ndarray:
        """Sorted ids of the non-empty blocks."""
        return np.flatnonzero(~self.empty)

    def decode(self, ids: np.ndarray) -> object:
        """Entropy-decode non-empty blocks ``ids`` in one call; the result feeds :meth:`spectra`."""
        return self._decode(np.asarray(ids, np.int64))

    def spectra(
        self, ids: np.ndarray, decoded: object, pos: np.ndarray, batch_last: bool = False
    ) -> np.ndarray:
        """DHT spectra (B, m, m, m) float32 of blocks ``ids`` (voxel values with
        :attr:`voxels`), normalised density times :attr:`scale`.  ``pos[i]`` is block
        ``i``'s index in the ``ids`` of the :meth:`decode` call that made ``decoded``, -1
        for an empty block (zero spectrum).  ``batch_last`` asks for a view of (m, m, m, B)
        memory where the source can give one (the stored subcubes; same values)."""
        return self._spectra(
            np.asarray(ids, np.int64), decoded, np.asarray(pos, np.int64), batch_last
        )


def stored_blocks(cv: codec.CompressedVolume) -> BlockSource:
    """The codec's own subcubes (level 1)."""

    def spectra(ids, rows, pos, batch_last):
        return codec.render_spectra(
            cv, ids, rows=rows[pos[pos >= 0]], dtype=np.float32, batch_last=batch_last
        )

    return BlockSource(
        n=cv.settings.block, overlap=cv.settings.overlap, shape=tuple(cv.shape),
        grid=tuple(cv.grid), empty=cv.empty, scale=1, values_per_block=cv.encoded.row_length,
        max_batch=1 << 30, voxels=False, _decode=lambda ids: codec.entropy_rows(cv, ids),
        _spectra=spectra,
    )  # fmt: skip


def choose_level(spacing: float, n: int, ratio: float, max_level: int) -> int:
    """The coarse level for a base plane of ``spacing`` voxels: the largest power of two
    ``s`` dividing ``n``, at most ``max_level``, with ``s * ratio <= spacing`` (1 if none)."""
    if ratio <= 0:
        return 1
    s = 1
    while 2 * s <= max_level and n % (2 * s) == 0 and 2 * s * ratio <= spacing + 1e-9:
        s *= 2
    return s


def coarse_slabs(slabs: int, n: int, s: int) -> int:
    """Depth slabs per coarse layer that keep the fine level's slab thickness: the fewest,
    at least ``min(n, slabs * s)``, that divide the layer's ``n`` coarse planes evenly.

    The macro-voxels' thickness along the ray, not their size across it, is what departs
    from voxel compositing on hard edges: on a 256^3 phantom with an opaque shell at 128^2
    (3.6 voxels per pixel, level 2, exponential), 3 / 6 / 8 slabs per coarse layer gave
    MSE 82 / 56 / 42 against ray casting, where the fine level's 3 slabs give 39.
    """
    want = min(n, slabs * s)
    return next(c for c in range(want, n + 1) if n % c == 0)


def coarse_view(view: View, s: int) -> View:
    """``view`` in the index frame of level ``s`` (fine index ``i = s y + (s - 1) / 2``):
    the same pixels, rays and ray parameter ``t``."""
    A = np.eye(4)
    A[:3, :3] /= s
    A[:3, 3] = -(s - 1) / (2.0 * s)
    return View(A @ view.pixel_to_index, view.width, view.height)


def _box_matrix(m: int, overlap: int, n: int, s: int) -> np.ndarray:
    """``W[u, y] = (1/s) sum_{j<s} exp(2 pi i u (overlap + s y + j) / m)``, complex64 (m, n/s):
    right-multiplied onto DFT coefficients (Eq. 1 normalisation) along one axis, it gives the
    means of the own voxels in runs of ``s``."""
    x = overlap + np.arange(n).reshape(n // s, s)
    E = np.exp(2j * np.pi * np.arange(m)[:, None, None] * x[None] / m)
    return E.mean(axis=2).astype(np.complex64)


def box_filter(spectra: np.ndarray, overlap: int, n: int, s: int) -> np.ndarray:
    """Own voxels of stored DHT spectra (B, m, m, m), averaged over ``s^3`` cubes: real
    (B, n/s, n/s, n/s) float32.

    The inverse DHT (Eq. 12) is ``f(x) = Re G(x) + Im G(x)`` with ``G(x) = sum_u H(u)
    exp(2 pi i u . x / m)``, which is separable, and so are the means: three small matrix
    products with :func:`_box_matrix`, the first on the real coefficients.
    """
    B, m = spectra.shape[0], spectra.shape[1]
    t = n // s
    W = _box_matrix(m, overlap, n, s)
    Wri = np.stack([W.real, W.imag], axis=-1).reshape(m, 2 * t)  # interleaved re, im
    H = np.asarray(spectra, np.float32).reshape(-1, m)
    X = (H @ Wri).view(np.complex64).reshape(B, m, m, t)  # (b, u0, u1, y2)
    # each product on a 2-D array: one BLAS call, not one per leading index
    X = (np.ascontiguousarray(X.transpose(0, 1, 3, 2)).reshape(-1, m) @ W).reshape(B, m, t, t)
    X = (np.ascontiguousarray(X.transpose(0, 2, 3, 1)).reshape(-1, m) @ W).reshape(B, t, t, t)
    return np.ascontiguousarray((X.real + X.imag).transpose(0, 3, 2, 1))  # (b, y0, y1, y2)


#: Zig-zag prefix a coarse level reads of each interior subcube: the coefficients whose
#: signed-frequency ranks (0, +1, -1, +2, ...; :func:`core.codec.zigzag.frequency_rank`) sum to at
#: most ``ceil(PREFIX_RANKS * m)`` (6 at m = 8: 84 of 512 positions).  Measured (X-ray at
#: levels 2 and 4, 4-9 voxels per pixel, against a 4x4-supersampled ray casting of the
#: decoded volume; MNI T1, the 256^3 phantom and a 64x56x72 hard-edged blob phantom, m = 8):
#: rank sums up to 6 change the MSE by -6 % .. +2 % (0.126 -> 0.126, 0.626 -> 0.588, 1.050
#: -> 1.072; 0.643 -> 0.641, 2.835 -> 2.822, 13.29 -> 13.41), up to 5 by up to +15 %, up to
#: 4 by up to +79 %.
PREFIX_RANKS = 0.75


def prefix_length(m: int, mode: str = "ranked", transform: str = "dht") -> int:
    """Zig-zag positions a coarse level reads of an interior ``m^3`` subcube
    (:data:`PREFIX_RANKS`); all ``m^3`` for the DHT in the ``paper`` order, which does not
    put low frequencies first.  For the DCT (``paper`` order: ``u + v + w`` ascending, index
    ``u`` is ``u/2`` cycles per subcube, as rank ``u`` is for the DHT) the coefficients with
    ``u + v + w <= ceil(PREFIX_RANKS * m)``: the same band and the same count."""
    if transform == "dct" and mode == "paper":
        zz = zigzag.zigzag_3d(m)
        return int(np.count_nonzero(zz.sum(axis=1) <= int(np.ceil(PREFIX_RANKS * m))))
    if mode != "ranked":
        return m**3
    zz = zigzag.zigzag_3d(m)
    ranks = zigzag.frequency_rank(m)[zz].sum(axis=1)  # the ranked order's rank sums, sorted
    return int(np.count_nonzero(ranks <= int(np.ceil(PREFIX_RANKS * m))))


@lru_cache(maxsize=32)
def _prefix_box(
    m: int, overlap: int, n: int, s: int, mode: str, count: int, transform: str = "dht"
) -> np.ndarray:
    """Real (count, (n/s)^3) matrix: the box means of :func:`box_filter` from the first
    ``count`` zig-zag coefficients.  DHT: ``cas`` = the real plus the imaginary part of the
    separable exponential means; DCT: the separable means of the DCT-III basis."""
    u = np.stack(np.unravel_index(zigzag.coefficient_order(m, mode)[:count], (m,) * 3), -1)
    if transform == "dct":
        x = overlap + np.arange(n).reshape(n // s, s)
        W = codec.transforms.dct_matrix(m)[:, x].mean(axis=2)  # (m, n/s): C[u, x] means
        E = W[u[:, 0], :, None, None] * W[u[:, 1], None, :, None] * W[u[:, 2], None, None, :]
        B = E.reshape(count, -1).astype(np.float32)
        B.setflags(write=False)
        return B
    W = _box_matrix(m, overlap, n, s).astype(np.complex128)
    E = W[u[:, 0], :, None, None] * W[u[:, 1], None, :, None] * W[u[:, 2], None, None, :]
    B = (E.real + E.imag).reshape(count, -1).astype(np.float32)
    B.setflags(write=False)
    return B


def coarse_blocks(cv: codec.CompressedVolume, s: int) -> BlockSource:
    """Super-blocks of level ``s``: ``s^3`` neighbouring subcubes, each box-filtered to
    ``(n/s)^3`` voxels of side ``s`` (:func:`box_filter`), assembled into one ``n^3`` block of
    voxel values without overlap (times ``s``).  Empty where all its subcubes are."""
    n = cv.settings.block
    if s < 2 or n % s or s & (s - 1):
        raise CvrSettingsError(f"coarse level must be a power of two >= 2 dividing n={n}, got {s}")
    G = np.asarray(cv.grid)
    Gc = -(-G // s)
    emp = np.ones(tuple(Gc * s), bool)
    emp[: G[0], : G[1], : G[2]] = cv.empty.reshape(tuple(G))
    empty = emp.reshape(Gc[0], s, Gc[1], s, Gc[2], s).all(axis=(1, 3, 5)).ravel()
    m = cv.m
    level = _CoarseLevel(
        cv=cv, s=s, G=G, Gc=Gc,
        delta=np.stack(np.unravel_index(np.arange(s**3), (s, s, s)), axis=-1),  # (s^3, 3)
        P=prefix_length(m, cv.settings.zigzag, cv.transform),
        scale=1.0 / cv.value_range if cv.value_range > 0 else 0.0,
    )  # fmt: skip
    return BlockSource(
        n=n, overlap=0, shape=tuple(int(x) for x in -(-np.asarray(cv.shape) // s)),
        grid=tuple(int(x) for x in Gc), empty=empty, scale=s,
        values_per_block=cv.encoded.row_length * s**3,
        max_batch=max(1, CHILD_VALUES // (s**3 * m**3)), voxels=True, _decode=level.decode,
        _spectra=level.spectra,
    )  # fmt: skip


@dataclass(frozen=True, eq=False)
class _CoarseLevel:
    """Level ``s`` of ``cv``: fine grid ``G`` and super-block grid ``Gc`` (3,), each child's
    offset ``delta`` (s^3, 3) in its super-block, the zig-zag prefix ``P`` read from interior
    subcubes and ``scale`` (1 / value range) taking dequantized values to density."""

    cv: codec.CompressedVolume
    s: int
    G: np.ndarray
    Gc: np.ndarray
    delta: np.ndarray
    P: int
    scale: float

    def children(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stored fine subcubes of super-blocks ``ids``: (K,) fine ids, (K,) the index of
        their super-block in ``ids`` (ascending) and (K,) their offset in it (0..s^3-1)."""
        G, s = self.G, self.s
        J = np.stack(np.unravel_index(ids, tuple(self.Gc)), axis=-1)  # (B, 3)
        g = J[:, None, :] * s + self.delta[None]  # (B, s^3, 3)
        inside = np.all(g < G, axis=-1)
        fine = np.where(inside, np.ravel_multi_index(tuple(np.minimum(g, G - 1).T), tuple(G)).T, 0)
        keep = inside & ~self.cv.empty[fine]
        sup, off = np.nonzero(keep)
        return fine[sup, off], sup, off

    def decode(self, ids: np.ndarray) -> tuple:
        """Interior subcubes: their zig-zag prefix only; subcubes crossing the volume's
        faces: whole rows, so that :func:`core.codec.crop_to_volume` can cut
        their noise outside the volume."""
        cv, m, P = self.cv, self.cv.m, self.P
        fine, sup, off = self.children(ids)
        starts = np.searchsorted(sup, np.arange(len(ids) + 1))
        edge = codec.edge_subcubes(cv, fine)
        if P >= m**3:
            edge[:] = True
        slot = np.empty(len(fine), np.int64)
        slot[~edge] = np.arange(np.count_nonzero(~edge))
        slot[edge] = np.arange(np.count_nonzero(edge))
        inner = np.ascontiguousarray(codec.entropy_rows(cv, fine[~edge], stop=1 + P)[:, : 1 + P])
        outer = codec.entropy_rows(cv, fine[edge])
        return inner, outer, edge, slot, fine, off, starts

    def spectra(
        self, ids: np.ndarray, decoded: tuple, pos: np.ndarray, batch_last: bool
    ) -> np.ndarray:
        """Voxel blocks of super-blocks ``ids`` (always (B, n, n, n), float32, times ``s``);
        ``pos`` is each one's place in ``decoded`` (-1: empty, left zero)."""
        cv, s = self.cv, self.s
        n, ov, m = cv.settings.block, cv.settings.overlap, cv.m
        t = n // s
        inner, outer, edge, slot, fine, off, starts = decoded
        B = len(ids)
        out = np.zeros((B, n, n, n), np.float32)
        have = np.flatnonzero(pos >= 0)
        if len(have):
            p = pos[have]
            counts = starts[p + 1] - starts[p]
            k = np.repeat(starts[p] - np.cumsum(np.r_[0, counts[:-1]]), counts) + np.arange(
                counts.sum()
            )  # the children, super-block by super-block
            owner = np.repeat(have, counts)
            tiles = np.empty((len(k), t, t, t), np.float32)
            e = edge[k]
            if np.any(~e):
                vals = codec.prefix_coefficients(cv, inner[slot[k[~e]]], self.P, self.scale)
                B_ = _prefix_box(m, ov, n, s, cv.settings.zigzag, self.P, cv.transform)
                tiles[~e] = (vals @ B_).reshape(-1, t, t, t)
            if np.any(e):
                spec = codec.render_spectra(
                    cv, fine[k[e]], rows=outer[slot[k[e]]], dtype=np.float32
                )
                tiles[e] = box_filter(spec, ov, n, s)
            d = self.delta[off[k]]  # the child's place in its super-block, in tiles
            tiled = out.reshape(B, s, t, s, t, s, t).transpose(0, 1, 3, 5, 2, 4, 6)
            tiled[owner, d[:, 0], d[:, 1], d[:, 2]] = tiles  # writes through into `out`
        out *= np.float32(s)
        return out
