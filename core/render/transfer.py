"""Opacity and colour transfer functions of normalised density (paper Sec. 3.3).

A :class:`TransferFunction` maps a normalised density ``D`` (nominally in
``[0, 1]``; values outside are clamped to it, which absorbs interpolation
overshoot and Fourier ringing) to

* an opacity per unit path length ``O(D)`` (unit = one voxel of index-space length), and
* a colour ``C(D)`` (RGB in ``[0, 1]``, not premultiplied).

Kinds:

``"xray"``
    Emission only, ``O = 0``; the image is ``k`` times the line integral of ``D``
    (Eqs. 17 and 27).  ``C(D) = D`` (grey).
``"exponential"``
    ``O(D) = 1 - exp(-k D)`` (Eq. 23).  A segment of length ``n`` has opacity
    ``1 - exp(-k sum D)`` exactly (Eq. 24).  ``C(D) = D``.
``"linear"``
    ``O(D) = min(1, k D)``.  ``C(D) = D``.
``"table"``
    ``A(D)`` = the opacity table interpolated linearly over ``T`` samples spaced
    uniformly on ``D in [0, 1]``; ``O(D) = 1 - (1 - A(D))**k``, so ``k`` scales the
    absorption coefficient (``k = 1``: the table itself, ``k = 0``: transparent,
    ``k = 2``: every voxel as opaque as two).  ``C(D)`` = the colour table,
    interpolated the same way (grey ``C(D) = D`` when no colour table is given).

All evaluation methods take and return float32 arrays and never produce NaN for
finite input.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass

import numpy as np

from ..errors import CvrFormatError, CvrInputError, CvrSettingsError
from ..files.guards import loads_json, read_bounded, shown

__all__ = ["TransferFunction", "KINDS", "load_table"]

KINDS = ("xray", "exponential", "linear", "table")

#: Largest accepted ``k`` (keeps ``k * D`` finite in float32).
K_MAX = 1e30

#: Samples of a table resampled from a file whose D column is not uniformly spaced.
RESAMPLE_T = 1024

#: Largest table file read (bytes): far above any real table, small enough to parse at once.
TABLE_MAX_BYTES = 1 << 22


def _f32(x: np.ndarray | float) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def _clamp01(d: np.ndarray | float) -> np.ndarray:
    return np.clip(_f32(d), np.float32(0), np.float32(1))


@dataclass(frozen=True, eq=False)
class TransferFunction:
    """Opacity/colour transfer function of normalised density.

    Parameters
    ----------
    kind : {"xray", "exponential", "linear", "table"}
    k : float
        Gain, finite, ``0 <= k <= 1e30`` (see the module docstring for its role per kind).
    opacity_table : array_like, shape (T,), optional
        Only for ``kind="table"`` (required there): opacity per unit length at ``k = 1``
        sampled at ``D = i / (T - 1)``, values in [0, 1], ``T >= 2``.
    color_table : array_like, shape (T, 3), optional
        Only for ``kind="table"``: RGB in [0, 1] at the same samples; omitted = grey.

    Raises
    ------
    CvrSettingsError
        Unknown kind, bad ``k``, tables missing/unexpected/out of range.
    """

    kind: str = "exponential"
    k: float = 1.0
    opacity_table: np.ndarray | None = None
    color_table: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise CvrSettingsError(
                f"unknown transfer function kind {self.kind!r}; use one of {', '.join(KINDS)}"
            )
        try:
            k = float(self.k)
        except (TypeError, ValueError):
            raise CvrSettingsError(f"k must be a number, got {self.k!r}") from None
        if not (np.isfinite(k) and 0.0 <= k <= K_MAX):
            raise CvrSettingsError(f"k must be finite and between 0 and {K_MAX:g}, got {self.k!r}")
        object.__setattr__(self, "k", k)
        if self.kind != "table":
            if self.opacity_table is not None or self.color_table is not None:
                raise CvrSettingsError(
                    f"opacity/colour tables are only used by kind='table', not {self.kind!r}"
                )
            return
        if self.opacity_table is None:
            raise CvrSettingsError("kind='table' needs an opacity_table (or use load_table)")
        op = _checked_table(self.opacity_table, "opacity_table", 1)
        object.__setattr__(self, "opacity_table", op)
        if self.color_table is not None:
            col = _checked_table(self.color_table, "color_table", 3)
            if col.shape[0] != op.shape[0]:
                raise CvrSettingsError(
                    f"color_table has {col.shape[0]} rows but opacity_table has {op.shape[0]}"
                )
            object.__setattr__(self, "color_table", col)

    # -- properties ---------------------------------------------------------------------

    @property
    def is_grey(self) -> bool:
        """True when ``C(D) = D`` on all three channels (no colour table)."""
        return self.color_table is None

    def describe(self) -> str:
        """Short human-readable description, e.g. ``"exponential k=2"`` (for file metadata)."""
        s = f"{self.kind} k={self.k:g}"
        if self.kind == "table":
            s += f" T={self.opacity_table.shape[0]}" + (" grey" if self.is_grey else " rgb")
        return s

    # -- evaluation ----------------------------------------------------------------------

    def _table_alpha(self, d: np.ndarray) -> np.ndarray:
        return _interp_uniform(self.opacity_table, d)

    def opacity(self, d: np.ndarray | float) -> np.ndarray:
        """Opacity per unit path length ``O(D)`` (Eq. 23 for ``"exponential"``).

        Parameters
        ----------
        d : array_like
            Normalised density, any shape (clamped to [0, 1]).

        Returns
        -------
        ndarray, float32, same shape, values in [0, 1].
        """
        d = _clamp01(d)
        k = np.float32(self.k)
        if self.kind == "xray":
            return np.zeros_like(d)
        if self.kind == "exponential":
            return -np.expm1(-k * d)
        if self.kind == "linear":
            return np.minimum(np.float32(1), k * d)
        if self.k == 1.0:
            return self._table_alpha(d)
        return self.segment_opacity(d, np.float32(1))

    def log_transmittance(self, d: np.ndarray | float) -> np.ndarray:
        """``log(1 - O(D))`` per unit length (the transformed density of Eq. 25).

        Returns
        -------
        ndarray, float32, same shape as ``d``; ``<= 0``, ``-inf`` where ``O(D) = 1``.
        """
        d = _clamp01(d)
        k = np.float32(self.k)
        if self.kind == "xray" or self.k == 0.0:
            return np.zeros_like(d)
        if self.kind == "exponential":
            return -k * d
        with np.errstate(divide="ignore"):
            if self.kind == "linear":
                return np.log1p(-np.minimum(np.float32(1), k * d))
            return k * np.log1p(-self._table_alpha(d))

    def segment_opacity(self, d: np.ndarray | float, n: np.ndarray | float) -> np.ndarray:
        """Opacity of a path of length ``n`` through constant density ``D``.

        ``1 - (1 - O(D))**n``: Eq. 26 with ``D = D_avg``; for ``"exponential"`` this is
        ``1 - exp(-k n D)``, i.e. Eq. 24 with ``sum D = n D``.  Evaluated as
        ``-expm1(n log(1 - O(D)))``: accurate for small opacities, exactly 0 for
        ``n = 0`` and 1 for ``O(D) = 1, n > 0``.

        Parameters
        ----------
        d : array_like
            Normalised density (clamped to [0, 1]).
        n : array_like
            Path length in voxels (index-space length), ``>= 0``; broadcast with ``d``.

        Returns
        -------
        ndarray, float32, broadcast shape, values in [0, 1].
        """
        n = np.maximum(_f32(n), np.float32(0))
        if self.kind == "exponential":
            # (k d) n, both factors finite and >= 0: no 0 * inf.
            return -np.expm1(-(np.float32(self.k) * _clamp01(d)) * n)
        lt = self.log_transmittance(d)
        with np.errstate(invalid="ignore"):
            o = -np.expm1(n * lt)
        return np.where(n > 0, o, np.float32(0)).astype(np.float32, copy=False)

    def color(self, d: np.ndarray | float) -> np.ndarray:
        """Colour ``C(D)``, not premultiplied.

        Returns
        -------
        ndarray, float32, shape ``d.shape + (3,)``, values in [0, 1].
        """
        c = self.color_compact(d)
        return np.broadcast_to(c, c.shape[:-1] + (3,)).copy() if c.shape[-1] == 1 else c

    def color_compact(self, d: np.ndarray | float) -> np.ndarray:
        """Like :meth:`color` but with one channel, shape ``d.shape + (1,)``, when grey.

        Renderers composite grey images on one channel and broadcast at the end.
        """
        d = _clamp01(d)
        if self.is_grey:
            return d[..., None]
        return _interp_uniform(self.color_table, d)


def _checked_table(t: np.ndarray, name: str, channels: int) -> np.ndarray:
    try:
        a = np.array(t, dtype=np.float64)
    except (TypeError, ValueError):
        raise CvrSettingsError(f"{name} must be numeric") from None
    want = "(T,)" if channels == 1 else f"(T, {channels})"
    ok = a.ndim == 1 if channels == 1 else (a.ndim == 2 and a.shape[1] == channels)
    if not ok or a.shape[0] < 2:
        raise CvrSettingsError(f"{name} must have shape {want} with T >= 2, got {a.shape}")
    if not np.isfinite(a).all() or a.min() < 0 or a.max() > 1:
        raise CvrSettingsError(f"{name} values must be finite and within [0, 1]")
    out = a.astype(np.float32)
    out.setflags(write=False)
    return out


def _interp_uniform(table: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``table`` (T, ...) sampled at ``D = i / (T - 1)``; d in [0, 1]."""
    last = table.shape[0] - 1
    x = d * np.float32(last)
    i = np.minimum(x.astype(np.intp), last - 1)
    f = x - i.astype(np.float32)
    lo = np.take(table, i, axis=0)
    hi = np.take(table, i + 1, axis=0)
    if table.ndim > 1:
        f = f[..., None]
    return lo + f * (hi - lo)


# -- table files --------------------------------------------------------------------------

_COLUMNS = ("D", "R", "G", "B", "A")


def load_table(path: str | os.PathLike, k: float = 1.0) -> TransferFunction:
    """Read a colour/opacity table file into a ``kind="table"`` transfer function.

    Formats (chosen by extension, ``.csv`` or ``.json``):

    * CSV: a header row naming the columns ``D, R, G, B, A`` (any order, case-insensitive;
      other columns ignored) or no header (then the first five columns are D, R, G, B, A).
      Blank lines and lines starting with ``#`` are skipped.
    * JSON: ``{"D": [...], "R": [...], "G": [...], "B": [...], "A": [...]}``, or a list of
      rows ``[{"D": ..., "R": ..., ...}, ...]`` or ``[[D, R, G, B, A], ...]``.

    ``D`` must be strictly increasing within [0, 1] (at least 2 rows; write a step as two
    close values such as 0.4999 and 0.5); ``R, G, B, A`` within [0, 1].  Outside the
    file's ``D`` range the first/last row is held.  If the ``D`` values are uniformly
    spaced from 0 to 1 the rows are used as-is; otherwise the table is resampled by
    linear interpolation at 1024 uniform points.  ``A`` is the opacity per unit path
    length (one voxel) at ``k = 1``.

    Parameters
    ----------
    path : str or path-like
    k : float
        Gain of the returned transfer function.

    Returns
    -------
    TransferFunction
        ``kind="table"`` with ``opacity_table`` (T,) and ``color_table`` (T, 3).

    Raises
    ------
    CvrInputError
        The file does not exist, is not a regular file (a folder, FIFO or device), is larger
        than :data:`TABLE_MAX_BYTES` or cannot be read.
    CvrFormatError
        The file cannot be parsed (JSON nested too deep or with huge integers included) or
        lacks columns.
    CvrSettingsError
        Values out of range, non-monotone ``D``, fewer than 2 rows.
    """
    path = os.fspath(path)
    p = shown(path)  # messages name the file on one line
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".csv", ".json"):
        raise CvrInputError(f"transfer-function table {p}: use a .csv or .json file")
    data = read_bounded(path, "transfer-function table", TABLE_MAX_BYTES)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise CvrInputError(f"cannot read transfer-function table {p}: not UTF-8 text") from None
    cols = _parse_csv(text, p) if ext == ".csv" else _parse_json(text, p)
    return _table_from_columns(cols, p, k)


def _parse_csv(text: str, p: str) -> np.ndarray:
    rows = [
        r
        for r in csv.reader(line for line in text.splitlines() if not line.lstrip().startswith("#"))
        if r and any(c.strip() for c in r)
    ]
    if not rows:
        raise CvrFormatError(f"{p}: the CSV file has no rows")
    head = [c.strip().upper() for c in rows[0]]
    if all(c in head for c in _COLUMNS):
        idx = [head.index(c) for c in _COLUMNS]
        rows = rows[1:]
    else:
        try:
            float(rows[0][0])
        except (ValueError, IndexError):
            raise CvrFormatError(
                f"{p}: the CSV header must name the columns D,R,G,B,A, got {rows[0]}"
            ) from None
        idx = list(range(5))
    out = np.empty((len(rows), 5))
    for j, r in enumerate(rows):  # one Python step per table row (tiny), not per voxel
        try:
            out[j] = [float(r[i]) for i in idx]
        except (ValueError, IndexError):
            raise CvrFormatError(
                f"{p}: row {j + 1} must hold five numbers D,R,G,B,A, got {r}"
            ) from None
    return out


def _parse_json(text: str, p: str) -> np.ndarray:
    obj = loads_json(text, f"transfer-function table {p}")  # bounded depth and digits
    try:
        if isinstance(obj, dict):
            lower = {str(key).upper(): v for key, v in obj.items()}
            missing = [c for c in _COLUMNS if c not in lower]
            if missing:
                raise CvrFormatError(f"{p}: JSON object lacks columns {missing}")
            a = np.array([lower[c] for c in _COLUMNS], dtype=np.float64).T
        elif isinstance(obj, list) and obj and all(isinstance(r, dict) for r in obj):
            rows = [{str(key).upper(): v for key, v in r.items()} for r in obj]
            a = np.array([[r[c] for c in _COLUMNS] for r in rows], dtype=np.float64)
        elif isinstance(obj, list):
            a = np.array(obj, dtype=np.float64)
        else:
            raise CvrFormatError(f"{p}: expected a JSON object of columns or a list of rows")
    except (KeyError, TypeError, ValueError) as exc:
        raise CvrFormatError(
            f"{p}: every row needs numeric D,R,G,B,A values ({type(exc).__name__}: {exc})"
        ) from None
    if a.ndim != 2 or a.shape[1] != 5:
        raise CvrFormatError(f"{p}: expected rows of five numbers D,R,G,B,A, got shape {a.shape}")
    return a


def _table_from_columns(a: np.ndarray, p: str, k: float) -> TransferFunction:
    if a.shape[0] < 2:
        raise CvrSettingsError(f"{p}: a table needs at least 2 rows, got {a.shape[0]}")
    if not np.isfinite(a).all():
        raise CvrSettingsError(f"{p}: the table contains NaN or Inf")
    d = a[:, 0]
    if d.min() < 0 or d.max() > 1:
        raise CvrSettingsError(f"{p}: D values must lie within [0, 1]")
    bad = np.flatnonzero(np.diff(d) <= 0)
    if bad.size:
        raise CvrSettingsError(
            f"{p}: D must be strictly increasing; row {bad[0] + 2} (D={d[bad[0] + 1]:g}) "
            f"does not exceed the row before (D={d[bad[0]]:g})"
        )
    v = a[:, 1:]
    if v.min() < 0 or v.max() > 1:
        name = _COLUMNS[1 + int(np.argwhere((v < 0) | (v > 1))[0, 1])]
        raise CvrSettingsError(f"{p}: column {name} has values outside [0, 1]")
    t = d.size
    uniform = np.linspace(0.0, 1.0, t)
    if not np.allclose(d, uniform, rtol=0, atol=1e-9):
        uniform = np.linspace(0.0, 1.0, RESAMPLE_T)
        v = np.stack([np.interp(uniform, d, v[:, c]) for c in range(4)], axis=1)
    return TransferFunction("table", k, opacity_table=v[:, 3], color_table=v[:, :3])
