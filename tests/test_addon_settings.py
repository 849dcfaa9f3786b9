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


# ---------------------------------------------------------------- import units and messages


def test_spacing_units_map_millimetres_to_metres():
    from cvr_addon import formats

    assert formats.unit_scale("AUTO", "/d/head.nhdr") == pytest.approx(1e-3)
    assert formats.unit_scale("AUTO", "/d/brain.nii.gz") == pytest.approx(1e-3)
    for as_stored in ("/d/a.npy", "/d/a.raw", "/d/a.cvr", "/d/a.mrc", "/d/a.tif"):
        assert formats.unit_scale("AUTO", as_stored) == 1.0, as_stored
    assert formats.unit_scale("MILLIMETRE", "/d/a.npy") == pytest.approx(1e-3)
    assert formats.unit_scale("MICROMETRE", "/d/a.tif") == pytest.approx(1e-6)
    assert formats.unit_scale("METRE", "/d/a.nhdr") == pytest.approx(1.0)
    assert formats.unit_scale("AS_STORED", "/d/a.nhdr") == 1.0
    # a scene whose unit is the centimetre: 1 mm = 0.1 scene units
    assert formats.unit_scale("AUTO", "/d/a.nrrd", 0.01) == pytest.approx(0.1)
    assert {k for k, _l, _d in formats.UNIT_ITEMS} == {
        "AUTO",
        "MILLIMETRE",
        "MICROMETRE",
        "METRE",
        "AS_STORED",
    }
    with pytest.raises(CvrSettingsError, match="unit must be one of"):
        formats.unit_scale("FURLONG", "/d/a.nrrd")


def test_raw_errors_name_the_dialog_fields(tmp_path):
    from core.errors import CvrInputError

    path = tmp_path / "v.raw"
    path.write_bytes(bytes(64 + 2 * 4 * 5 * 6))
    req = addon_pipeline.ImportRequest(
        path=str(path), raw_shape=(4, 5, 6), raw_dtype="uint16", raw_offset=0
    )
    with pytest.raises(CvrInputError) as e:
        addon_pipeline.prepare(req)
    msg = str(e.value)
    assert "Header Bytes" in msg and "Raw Shape" in msg and "Raw Type" in msg, msg
    assert "raw_" not in msg, msg
    ok = dataclasses.replace(req, raw_offset=64, block=4)
    assert addon_pipeline.prepare(ok).shape == (4, 5, 6)
    # every field named in a message is one the import dialog offers
    fields = _assignments(ADDON / "import_operator.py")
    for name, _label in addon_pipeline.RAW_FIELD_LABELS:
        assert name in fields, name


def test_missing_numpy_is_one_message_with_the_install_command(monkeypatch):
    import importlib.util

    import cvr_addon

    assert cvr_addon.numpy_problem() is None
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "numpy" else real(name, *a)
    )
    msg = cvr_addon.numpy_problem("/opt/blender/4.3/python/bin/python3.11")
    assert '"/opt/blender/4.3/python/bin/python3.11" -m pip install numpy' in msg
    assert "\n" not in msg
    with pytest.raises(cvr_addon.MissingDependency, match="pip install numpy"):
        cvr_addon.register()


def test_an_empty_numpy_folder_is_no_numpy(monkeypatch, tmp_path):
    """A folder named numpy without NumPy in it imports as a namespace package."""
    import importlib.machinery
    import importlib.util

    import cvr_addon

    real = importlib.util.find_spec
    spec = importlib.machinery.ModuleSpec("numpy", None, is_package=True)
    spec.submodule_search_locations = [str(tmp_path / "numpy")]
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: spec if name == "numpy" else real(name, *a)
    )
    msg = cvr_addon.numpy_problem("/usr/bin/python3.13")
    assert "sudo apt install python3-numpy" in msg and "pip" not in msg  # PEP 668 Pythons
