"""Render each volume of a scene with the core and composite them into one layer (no bpy).

A :class:`VolumeJob` holds everything one volume needs (the compressed volume, its
:class:`~cvr_addon.camera_map.ViewMapping`, transfer function, method, quality), read
from Blender beforehand, so this module runs without bpy (and in a worker thread).

Depth: the core gives the opacity-weighted mean depth where a volume is seen;
:meth:`ViewMapping.depth_to_z` turns it into Blender's Z (camera-space depth in
world units).  Where a pixel shows the volume but the renderer reports no depth
(X-ray images, the ray caster) the Z of the volume's centre is used.

Magnified views: where a pixel is narrower than ``min_footprint`` voxels (a camera
close to a small volume) the volume is rendered (with the exceptions below) at a coarser
resolution whose pixels are ``min_footprint`` voxels wide, and the image is
resampled bilinearly to the full size (:func:`resample`).  A volume holds no
detail below a voxel, so this loses little, costs fewer pixels, and avoids the
Fourier projection's artefacts at sub-voxel pixel spacing.  ``min_footprint=None``
renders at full size.  Fourier renders the core puts on a layer path
(``core.render.pipeline.render_path``: ``layers`` or ``pinhole-layers``) with a preset
that floors the base plane at the voxels (``QualityPreset.min_spacing >= 1``: Fast and
Balanced) are not resampled: the core keeps the base plane at the voxel spacing itself
and warps it to the pixels, so resampling gains nothing.  ``HIGH``, ray casting and a
pinhole eye inside the volume (its near box ray cast at the pixels' resolution) are still
resampled.  docs/rendering.md ("Magnified views in Blender") names the measurement.

Several volumes are composited front to back per pixel, ordered by their depth at
that pixel, with the premultiplied *over* operator.  This treats each volume as a
single semi-transparent layer at its mean depth: exact for volumes that do not
overlap along a ray, an approximation where they interpenetrate.  The combined
depth is the opacity-weighted mean of the layers' depths.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._core import core_module
from .camera_map import ViewMapping

__all__ = [
    "METHODS",
    "QUALITIES",
    "quality_items",
    "EMPTY_Z",
    "VolumeJob",
    "Layer",
    "DEFAULT_MIN_FOOTPRINT",
    "render_volume",
    "resample",
    "composite",
    "render_all",
    "exr_depth",
    "exr_attributes",
]

METHODS = ("FOURIER", "RAYCAST")


def _presets() -> dict[str, Any]:
    """The core's quality presets the add-on offers (those on the layer paths), by the
    add-on's upper-case name."""
    table = core_module("render.pipeline").QUALITY_PRESETS
    return {name.upper(): p for name, p in table.items() if p.layers}


#: Quality presets offered (``core.render.pipeline.QUALITY_PRESETS`` on the layer paths).
QUALITIES = tuple(_presets())


def quality_items() -> list[tuple[str, str, str]]:
    """Blender enum items ``(KEY, label, description)`` of :data:`QUALITIES`, each with its
    preset's own one-line description."""
    return [(key, key.title(), p.description) for key, p in _presets().items()]


#: Depth written for empty pixels (what Blender's own Z pass holds for the background).
EMPTY_Z = 1e10
#: Narrowest pixel (in voxels) rendered directly; narrower ones are resampled.
DEFAULT_MIN_FOOTPRINT = 1.0

Progress = Callable[[float, str], None]
Cancel = Callable[[], bool]


@dataclass(frozen=True, eq=False)
class VolumeJob:
    """One volume to render: data, view and settings (no Blender objects)."""

    name: str
    compressed: Any  # core.codec.CompressedVolume
    mapping: ViewMapping
    tf: Any  # core.render.transfer.TransferFunction
    method: str = "FOURIER"
    quality: str = "BALANCED"
    source: str = ""
    min_footprint: float | None = DEFAULT_MIN_FOOTPRINT

    def __post_init__(self) -> None:
        errors = core_module("errors")
        if self.method not in METHODS:
            raise errors.CvrSettingsError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.quality not in QUALITIES:
            raise errors.CvrSettingsError(
                f"quality must be one of {QUALITIES}, got {self.quality!r}"
            )

    @property
    def centre_z(self) -> float:
        """Blender Z of the centre of the volume box."""
        centre = (np.asarray(self.compressed.shape, dtype=np.float64) - 1.0) / 2.0
        return float(self.mapping.index_to_pixel(centre)[2])

    def options(self) -> Any:
        """The core's ``RenderOptions`` of this job's Fourier render."""
        return core_module("render.pipeline").RenderOptions(quality=self.quality.lower())

    def core_handles_magnification(self) -> bool:
        """Whether the core renders this job's magnified view well at full size: a Fourier
        render the core puts on a layer path (``render_path``: orthographic, or a pinhole
        camera with the eye well outside the volume) with a preset whose base plane is
        floored at the voxels (``min_spacing >= 1``).  A pinhole eye inside or next to the
        volume is split (its near box is ray cast at the full pixel resolution), so it is
        rendered coarser and resampled."""
        if self.method != "FOURIER" or _presets()[self.quality].min_spacing < 1.0:
            return False
        render = core_module("render.pipeline")
        path = render.render_path(
            self.compressed, self.mapping.core_view(), self.tf, self.options()
        )
        return path in ("layers", "pinhole-layers")

    def render_mapping(self) -> ViewMapping:
        """The view actually rendered: the camera's, or a coarser one (module docstring)."""
        if self.min_footprint is None or self.core_handles_magnification():
            return self.mapping
        fp = self.mapping.pixel_footprint(self.compressed.shape)
        if fp >= self.min_footprint or fp <= 0:
            return self.mapping
        return self.mapping.coarser(self.min_footprint / fp)


@dataclass(eq=False)
class Layer:
    """A rendered volume: premultiplied RGBA (row 0 top) and Blender Z (``inf`` = empty).

    ``size`` is the ``(width, height)`` it was rendered at before any resampling.
    """

    name: str
    rgba: np.ndarray
    z: np.ndarray
    seconds: float
    stats: Any = None  # core.render.pipeline.RenderStats of the render
    size: tuple[int, int] = (0, 0)


def _bilinear_weights(n_out: int, n_in: int, factor: float):
    """Source indices and weights of full-resolution pixel centres in a coarser image."""
    x = (np.arange(n_out) + 0.5) / factor - 0.5
    x = np.clip(x, 0.0, n_in - 1.0)
    i0 = np.minimum(np.floor(x).astype(np.int64), max(n_in - 2, 0))
    w = x - i0
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, w


def resample(rgba: np.ndarray, z: np.ndarray, width: int, height: int, fx: float, fy: float):
    """Bilinear upsampling of a coarse layer to ``width x height``: ``(rgba, z)``.

    ``fx``/``fy``: full-resolution pixels per coarse pixel.  Colour is premultiplied, so
    it interpolates as it is; depth is interpolated with alpha weights (``inf`` where
    no coarse neighbour is seen).
    """
    h_in, w_in = rgba.shape[:2]
    c0, c1, wc = _bilinear_weights(width, w_in, fx)
    r0, r1, wr = _bilinear_weights(height, h_in, fy)

    def interp(a: np.ndarray) -> np.ndarray:
        top = a[r0][:, c0] * (1 - wc)[None, :, None] + a[r0][:, c1] * wc[None, :, None]
        bot = a[r1][:, c0] * (1 - wc)[None, :, None] + a[r1][:, c1] * wc[None, :, None]
        return top * (1 - wr)[:, None, None] + bot * wr[:, None, None]

    alpha = np.clip(rgba[..., 3:4].astype(np.float64), 0.0, 1.0)
    finite = np.isfinite(z)[..., None] & (alpha > 0)
    zw = np.where(finite, alpha, 0.0)
    zz = np.where(finite, np.where(np.isfinite(z), z, 0.0)[..., None] * zw, 0.0)
    out = interp(rgba.astype(np.float64))
    num, den = interp(zz)[..., 0], interp(zw)[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(den > 1e-12, num / np.maximum(den, 1e-300), np.inf)
    return out.astype(np.float32), depth.astype(np.float32)


def _call_renderer(job: VolumeJob, view, progress: Progress | None, cancel: Cancel | None):
    render = core_module("render.pipeline")
    errors = core_module("errors")
    if job.method == "RAYCAST":  # orthographic or perspective: the ground truth for both
        if cancel is not None and cancel():
            raise errors.CvrCancelled("render cancelled")
        return render.render_raycast(job.compressed, view, job.tf)
    return render.render(
        job.compressed, view, job.tf, job.options(), progress=progress, cancel=cancel
    )


def render_volume(
    job: VolumeJob, progress: Progress | None = None, cancel: Cancel | None = None
) -> Layer:
    """Render one volume; ``CvrCancelled`` when ``cancel()`` turns true."""
    t0 = time.perf_counter()
    mapping = job.render_mapping()
    result = _call_renderer(job, mapping.core_view(), progress, cancel)
    rgba = np.ascontiguousarray(result.rgba, dtype=np.float32)
    z = mapping.depth_to_z(result.depth).astype(np.float32)
    seen = rgba[..., 3] > 0
    z = np.where(seen & ~np.isfinite(z), np.float32(job.centre_z), z)
    z = np.where(seen, z, np.float32(np.inf)).astype(np.float32)
    full = job.mapping
    if (mapping.width, mapping.height) != (full.width, full.height):
        f = np.linalg.norm(mapping.pixel_to_index[:3, 0]) / np.linalg.norm(
            full.pixel_to_index[:3, 0]
        )
        rgba, z = resample(rgba, z, full.width, full.height, f, f)
    return Layer(
        job.name, rgba, z, time.perf_counter() - t0, result.stats, (mapping.width, mapping.height)
    )


def composite(layers: Sequence[Layer]) -> tuple[np.ndarray, np.ndarray]:
    """Front-to-back composite of layers by per-pixel depth: ``(rgba, z)``.

    See the module docstring for the approximation.  ``z`` is ``inf`` where no
    layer is seen.
    """
    if not layers:
        raise core_module("errors").CvrSettingsError("nothing to composite")
    if len(layers) == 1:
        return layers[0].rgba, layers[0].z
    shape = layers[0].rgba.shape
    if any(layer.rgba.shape != shape for layer in layers):
        raise core_module("errors").CvrSettingsError("layers of different sizes")
    z = np.stack([layer.z for layer in layers])
    order = np.argsort(z, axis=0, kind="stable")
    z = np.take_along_axis(z, order, axis=0)
    rgba = np.stack([layer.rgba for layer in layers])
    rgba = np.take_along_axis(rgba, order[..., None], axis=0)
    over = core_module("render.composite").composite_front_to_back
    out = np.zeros(shape, np.float64)  # premultiplied RGBA, alpha channel included
    acc_a = np.zeros(shape[:2], np.float64)  # accumulated opacity (clipped to [0, 1])
    znum = np.zeros(shape[:2], np.float64)
    zden = np.zeros(shape[:2], np.float64)
    for i in range(len(layers)):
        a = np.clip(rgba[i, ..., 3].astype(np.float64), 0.0, 1.0)
        w = (1.0 - acc_a) * a  # the light this layer adds, for its depth
        finite = np.isfinite(z[i])
        znum += np.where(finite, w * np.where(finite, z[i], 0.0), 0.0)
        zden += np.where(finite, w, 0.0)
        over(out, acc_a, rgba[i], a)  # Eqs. 29-30, the over operator
    with np.errstate(invalid="ignore", divide="ignore"):
        depth = np.where(zden > 1e-12, znum / np.maximum(zden, 1e-300), np.inf)
    return out.astype(np.float32), depth.astype(np.float32)


def render_all(
    jobs: Sequence[VolumeJob], progress: Progress | None = None, cancel: Cancel | None = None
) -> tuple[np.ndarray, np.ndarray, list[Layer]]:
    """Render every job and composite them: ``(rgba, z, layers)``."""
    if not jobs:
        raise core_module("errors").CvrInputError("there is no compressed volume to render")
    layers: list[Layer] = []
    for i, job in enumerate(jobs):

        def sub(fraction: float, message: str, i: int = i) -> None:
            if progress is not None:
                progress((i + fraction) / len(jobs), message)

        layers.append(render_volume(job, sub, cancel))
    rgba, z = composite(layers)
    if progress is not None:
        progress(1.0, "done")
    return rgba, z, layers


def exr_depth(z: np.ndarray) -> np.ndarray:
    """Z for the EXR Depth pass: finite everywhere, :data:`EMPTY_Z` where nothing is seen."""
    return np.where(np.isfinite(z), z, np.float32(EMPTY_Z)).astype(np.float32)


def exr_attributes(
    jobs: Sequence[VolumeJob], layers: Sequence[Layer], seconds: float, frame: int = 0
) -> dict:
    """The ``cvr.*`` header attributes of a rendered layer.

    ``cvr.pixel_to_index`` is the first volume's matrix (see
    :class:`~cvr_addon.camera_map.ViewMapping` for its meaning per camera kind);
    ``cvr.volumes`` (JSON) lists every volume with its own matrix.
    """
    first = jobs[0]
    m = first.mapping
    volumes = []
    for job, layer in zip(jobs, layers, strict=True):
        volumes.append(
            {
                "name": job.name,
                "source": job.source,
                "shape": [int(v) for v in job.compressed.shape],
                "spacing": [float(v) for v in job.compressed.spacing],
                "block": int(job.compressed.settings.block),
                "pixel_to_index": job.mapping.pixel_to_index.tolist(),
                "tf": job.tf.kind,
                "k": float(job.tf.k),
                "method": job.method.lower(),
                "quality": job.quality.lower(),
                "render_size": [int(layer.size[0]), int(layer.size[1])],
                "render_seconds": float(layer.seconds),
            }
        )
    attrs: dict[str, Any] = {
        "cvr.camera": m.kind,
        "cvr.pixel_to_index": m.pixel_to_index,
        "cvr.depth_scale": repr(float(m.depth_scale)),
        "cvr.depth_model": (
            "Z = depth_scale * s, ray p(s) = eye + s K [c+.5, r+.5, 1], pixel_to_index = [K eye]"
            if m.is_perspective
            else "Z = depth_scale * t, ray p(t) = pixel_to_index [c+.5, r+.5, t, 1]"
        ),
        "cvr.method": first.method.lower(),
        "cvr.quality": first.quality.lower(),
        "cvr.tf": first.tf.kind,
        "cvr.k": float(first.tf.k),
        "cvr.block": int(first.compressed.settings.block),
        "cvr.source": first.source or first.name,
        "cvr.render_seconds": float(seconds),
        "cvr.render_size": json.dumps([int(v) for v in layers[0].size]),
        "cvr.frame": int(frame),
        "cvr.volumes": json.dumps(volumes),
    }
    if not m.is_perspective:
        d = m.pixel_to_index[:3, 2]
        attrs["cvr.view_dir"] = json.dumps([float(x) for x in d / np.linalg.norm(d)])
    return attrs
