"""Transfer functions from an object's settings; the Colour Ramp one is edited in Blender's
own ColorRamp widget, held by a Blend texture, and sampled into the core's tables.

The ramp's position is the normalised density ``D`` in [0, 1]; its RGB is the
colour ``C(D)`` and its alpha the opacity per voxel of path length ``A(D)`` at
``k = 1`` (:class:`core.render.transfer.TransferFunction`, kind ``"table"``).
"""

from __future__ import annotations

import bpy
import numpy as np

from ._core import core_module

__all__ = ["TABLE_SAMPLES", "DEFAULT_RAMP", "new_ramp_texture", "sample_ramp", "transfer_function"]

#: Samples taken from the ramp (the table's T).
TABLE_SAMPLES = 256

#: (position, (r, g, b, a)) of a new ramp: air clear, soft tissue faint red, bone white.
DEFAULT_RAMP = (
    (0.0, (0.0, 0.0, 0.0, 0.0)),
    (0.25, (0.7, 0.25, 0.15, 0.0)),
    (0.45, (0.9, 0.6, 0.45, 0.03)),
    (1.0, (1.0, 1.0, 0.95, 0.4)),
)

_KINDS = {"XRAY": "xray", "EXPONENTIAL": "exponential", "LINEAR": "linear", "TABLE": "table"}


def new_ramp_texture(owner: str) -> bpy.types.Texture:
    """A new Blend texture with a colour ramp set to :data:`DEFAULT_RAMP`."""
    tex = bpy.data.textures.new(f"{owner} Ramp", type="BLEND")
    tex.use_color_ramp = True
    ramp = tex.color_ramp
    elements = ramp.elements
    while len(elements) > 1:
        elements.remove(elements[-1])
    elements[0].position, elements[0].color = DEFAULT_RAMP[0][0], DEFAULT_RAMP[0][1]
    for pos, color in DEFAULT_RAMP[1:]:
        elements.new(pos).color = color
    return tex


def sample_ramp(ramp: bpy.types.ColorRamp, samples: int = TABLE_SAMPLES):
    """``(opacity (T,), colour (T, 3))`` float32 at ``D = i / (T - 1)``, clipped to [0, 1]."""
    values = np.array([ramp.evaluate(i / (samples - 1)) for i in range(samples)], np.float64)
    values = np.clip(values, 0.0, 1.0)
    return values[:, 3].astype(np.float32), values[:, :3].astype(np.float32)


def transfer_function(obj: bpy.types.Object):
    """The core TransferFunction of a CVR object's settings (``CvrSettingsError`` if unusable)."""
    transfer = core_module("render.transfer")
    s = obj.cvr
    kind = _KINDS[s.transfer_function]
    if kind != "table":
        return transfer.TransferFunction(kind, float(s.k))
    tex = s.ramp
    if tex is None or not tex.use_color_ramp or tex.color_ramp is None:
        raise core_module("errors").CvrSettingsError(
            f"'{obj.name}' uses the Colour Ramp transfer function but has no colour ramp: "
            "choose a texture with a colour ramp, or switch the transfer function away and back"
        )
    opacity, colour = sample_ramp(tex.color_ramp)
    return transfer.TransferFunction("table", float(s.k), opacity_table=opacity, color_table=colour)
