"""Rendering straight from the stored coefficients (paper Sec. 3), and the reference.

Map
---
``pipeline``                ``render(cv, view, tf, options)``: chooses the path for a view
                            (``render_path``) and runs it with a ``QualityPreset``;
                            ``render_raycast``: decode + ray cast, the ground truth
``camera``                  orthographic views: which ray goes through which pixel
``perspective``             pinhole views in array-index space
``transfer``                opacity and colour transfer functions (Sec. 3.3), table files
``fourier_projection``      subcube projection images by the projection-slice theorem (3.1)
``placement``               where subcubes land in the image (per-subcube compositing)
``composite``               macro-voxel aggregation and front-to-back compositing (Eqs. 19-30)
``lod``                     levels of detail: stored or coarser blocks for a layer renderer
``layers``                  the layer-compositing loop shared by both camera models
``shear_warp``              orthographic views: layers on a base plane, then one 2-D warp
``perspective_shear_warp``  pinhole cameras: layers on a perspective base plane
``perspective_split``       an eye inside or next to the volume: near box ray cast + layers
``raycast``                 the spatial-domain ray caster (reference and near box)
"""

from .camera import View, orthographic_view
from .perspective import PerspectiveView
from .pipeline import (
    QUALITY_PRESETS,
    QualityPreset,
    RenderOptions,
    RenderResult,
    RenderStats,
    render,
    render_path,
    render_raycast,
)
from .transfer import TransferFunction, load_table

__all__ = [
    "QUALITY_PRESETS",
    "PerspectiveView",
    "QualityPreset",
    "RenderOptions",
    "RenderResult",
    "RenderStats",
    "TransferFunction",
    "View",
    "load_table",
    "orthographic_view",
    "render",
    "render_path",
    "render_raycast",
]
