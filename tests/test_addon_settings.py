"""The add-on's settings come from the core: quality items from the render presets, the
importer's ranges from the codec (no bpy: the pure tables, and the sources parsed)."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import numpy as np
import pytest

from core import codec
from core.codec import EncodeSettings
from core.errors import CvrSettingsError
from core.render import pipeline as render
from core.render.camera import orthographic_view
from core.render.perspective import look_at
from core.render.transfer import TransferFunction
from core.volume import as_volume
from cvr_addon import layers
from cvr_addon import pipeline as addon_pipeline

ADDON = Path(__file__).resolve().parents[1] / "cvr_addon"


def _assignments(path: Path) -> dict[str, ast.expr]:
    """Module- and class-level ``name = value`` / ``name: T`` of a source file."""
    out: dict[str, ast.expr] = {}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            out[node.targets[0].id] = node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            # bpy properties are class annotations: ``block: IntProperty(...)``
            out[node.target.id] = node.value or node.annotation
    return out


def test_quality_items_are_the_core_presets():
    presets = {k: p for k, p in render.QUALITY_PRESETS.items() if p.layers}
    assert layers.QUALITIES == tuple(k.upper() for k in presets)
    assert layers.quality_items() == [
        (k.upper(), k.title(), p.description) for k, p in presets.items()
    ]
    src = _assignments(ADDON / "properties.py")
    assert ast.unparse(src["QUALITY_ITEMS"]) == "quality_items()"  # no table of its own


@pytest.mark.parametrize("name", list(render.QUALITY_PRESETS))
def test_preset_descriptions_say_what_the_preset_does(name):
    p = render.QUALITY_PRESETS[name]
    d = p.description.lower()
    assert d and "\n" not in d and len(d) < 160
    assert ("trilinear" in d) == (p.scheme == "trilinear")
    if p.layers:
        assert ("bilinear" in d) == (p.kernel == "bilinear")
        assert ("twice the pixel band" in d) == (p.oversample == 2)
        assert ("at the voxels" in d) == (p.min_spacing >= 1.0)
        assert ("super-blocks" in d) == (p.lod_ratio == 1.0)  # from one voxel per pixel


def test_importer_ranges_are_the_codecs():
    lim = addon_pipeline.ENCODE_LIMITS
    assert (lim.block_default, lim.psnr_default) == (codec.DEFAULT_BLOCK, codec.DEFAULT_PSNR)
    ok = EncodeSettings(block=lim.block_min).resolved()
    assert ok.block == lim.block_min and ok.pad == lim.block_min // 2
    EncodeSettings(block=lim.block_max, pad=lim.pad_max).resolved()
    for bad in (
        dict(block=lim.block_min - 1), dict(block=lim.block_max + 1),
        dict(block=lim.block_max, pad=lim.pad_max + 1),
        dict(psnr=np.nextafter(lim.psnr_min, 0)), dict(psnr=np.nextafter(lim.psnr_max, 1e9)),
        dict(bits=lim.bits_min - 1), dict(bits=lim.bits_max + 1),
    ):  # fmt: skip
        with pytest.raises(CvrSettingsError):
            EncodeSettings(**bad).resolved()
    for good in (
        dict(psnr=lim.psnr_min), dict(psnr=lim.psnr_max),
        dict(bits=lim.bits_min), dict(bits=lim.bits_max), dict(bits=lim.bits_default),
    ):  # fmt: skip
        EncodeSettings(**good).resolved()


def test_importer_properties_use_the_limits():
    """Every numeric bound of the importer's encoding properties is read from LIMITS."""
    src = _assignments(ADDON / "import_operator.py")
    for prop in ("block", "psnr", "bits", "pad"):
        call = src[prop]
        assert isinstance(call, ast.Call), prop
        for kw in call.keywords:
            if kw.arg in ("default", "min", "max") and not (prop == "pad" and kw.arg == "min"):
                assert "LIMITS." in ast.unparse(kw.value), (prop, kw.arg)


def _cv(shape=(24, 20, 28)) -> codec.CompressedVolume:
    rng = np.random.default_rng(3)
    vol = as_volume(rng.random(shape).astype(np.float32))
    return codec.encode(vol, EncodeSettings(block=4, bits=6))


def test_render_path_is_the_path_render_takes():
    cv = _cv()
    tf = TransferFunction("exponential", 1.0)
    centre = (np.asarray(cv.shape) - 1) / 2.0
    cases = {
        "layers": orthographic_view(cv.shape, (0.3, 0.5, 0.8), size=(24, 24)),
        "pinhole-layers": look_at(centre + [0, 0, -200.0], centre, 24, 24, 20.0),
        "split": look_at(centre + [0, 0, -16.0], centre, 24, 24, 60.0),
    }
    compositing = {"layers": "layers", "pinhole-layers": "layers", "split": "split"}
    for want, view in cases.items():
        assert render.render_path(cv, view, tf) == want
        assert render.render_path(cv.shape, view, tf) == want
        res = render.render(cv, view, tf)
        assert res.stats.compositing == compositing[want]
        paper = render.RenderOptions(quality="paper")
        assert render.render_path(cv, view, tf, paper) == "subcubes"
        assert render.render(cv, view, tf, paper).stats.compositing == "subcubes"


def test_render_accepts_a_preset_and_options():
    cv = _cv()
    tf = TransferFunction("exponential", 1.0)
    view = orthographic_view(cv.shape, (0.3, 0.5, 0.8), size=(20, 20))
    named = render.render(cv, view, tf, quality="balanced")
    preset = dataclasses.replace(render.QUALITY_PRESETS["balanced"])
    same = render.render(cv, view, tf, render.RenderOptions(quality=preset))
    np.testing.assert_array_equal(named.rgba, same.rgba)
    one = dataclasses.replace(preset, layer_slabs=1, slab_voxels=None)
    assert render.render(cv, view, tf, quality=one).stats.projected > 0
    d = named.stats.to_dict()
    assert d["compositing"] == "layers" and "near_radius" not in d
    with pytest.raises(CvrSettingsError, match="quality"):
        render.render(cv, view, tf, quality="best")
    with pytest.raises(CvrSettingsError, match="paper"):
        render.render(cv, view, tf, quality="paper", compositing="layers")
    with pytest.raises(CvrSettingsError, match="batch_pixels"):
        render.RenderOptions(batch_pixels=0).resolved()
