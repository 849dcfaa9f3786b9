"""Checks of the installed extension inside Blender, run in a process of their own.

Usage (``BLENDER_USER_RESOURCES`` keeps Blender away from your own configuration)::

    python tests/blender_runner.py --zip dist/cvr-0.1.0.zip [--scratch DIR] [CHECK ...]
    BLENDER_USER_RESOURCES=/tmp/cvr-ur blender --background --factory-startup \\
        --python tests/blender_runner.py -- --zip dist/cvr-0.1.0.zip [CHECK ...]

With the ``bpy`` module the runner points ``BLENDER_USER_RESOURCES`` at a new
temporary folder itself (before importing bpy) unless it is already set; inside
a Blender binary bpy is loaded before this script starts, so the variable must
be set by the caller and the runner refuses to run without it.  With no CHECK
names every check runs, in the order below; named checks run together with
their prerequisites (``install`` and so on).  ``--list`` prints the names.

Without ``--zip`` the package is first built from this checkout into a
temporary folder (``cvr_addon/build.py``, loaded by path).

Each check prints one ``CVR-CHECK {json}`` line (see tests/blender_support.py);
the exit status is 1 when any check failed.  Checks share one Blender session
and always run in the canonical order (``install`` first, ``uninstall`` last);
a check whose prerequisite failed is reported as failed without running, one
whose prerequisite was skipped is skipped.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1] / "sample_scenes"))
from blender_setup import set_image_format  # noqa: E402
from blender_support import CheckResult, encode_result, headsq_path  # noqa: E402

PKG_ID = "cvr"
REPO_MODULE = "user_default"
MODULE = f"bl_ext.{REPO_MODULE}.{PKG_ID}"
CLASS_NAMES = (
    "CVRObjectSettings",
    "CVRSceneSettings",
    "CVR_OT_import_volume",
    "CVR_OT_render",
    "CVR_OT_setup_compositing",
    "CVR_OT_build_preview",
    "CVR_PT_compressed_volume",
    "CVR_PT_volume_layer",
    "CVR_FH_import_volume",
)
# Property groups are not exposed in bpy.types; everything else is.
PROPERTY_GROUPS = ("CVRObjectSettings", "CVRSceneSettings")
OPERATORS = ("import_volume", "render", "setup_compositing", "build_preview")
HANDLER_LISTS = (
    "render_init",
    "render_pre",
    "frame_change_post",
    "render_complete",
    "render_cancel",
    "depsgraph_update_post",
)
SETTINGS_FIELDS = {
    "is_cvr": "BOOLEAN",
    "source_path": "STRING",
    "storage": "ENUM",
    "sidecar_path": "STRING",
    "transfer_function": "ENUM",
    "k": "FLOAT",
    "quality": "ENUM",
    "method": "ENUM",
    "render_with_scene": "BOOLEAN",
    "compressed_bytes": "FLOAT",
    "raw_bytes": "FLOAT",
    "psnr": "FLOAT",
    "block": "INT",
    "shape": "INT",
    "spacing": "FLOAT",
    "ramp": "POINTER",
    "is_preview": "BOOLEAN",
}
SCENE_FIELDS = {
    "output_path": "STRING",
    "write_png": "BOOLEAN",
    "resample_magnified": "BOOLEAN",
    "compositing_mode": "ENUM",
    "layer_with_scene": "BOOLEAN",
    "last_error": "STRING",
}
SETTINGS_ENUMS = {
    "storage": {"EMBEDDED", "SIDECAR"},
    "transfer_function": {"XRAY", "EXPONENTIAL", "LINEAR", "TABLE"},
    "quality": {"FAST", "BALANCED", "HIGH"},
    "method": {"FOURIER", "RAYCAST"},
}


class Skip(Exception):
    """Raised by a check that cannot run here (missing data or core modules)."""


@dataclass
class Session:
    """State shared by the checks of one run."""

    zip_path: Path
    scratch: Path
    passed: set[str] = field(default_factory=set)
    skipped: set[str] = field(default_factory=set)
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Check:
    name: str
    func: Callable[[Session], None]
    needs: tuple[str, ...]
    groups: frozenset[str]
    rank: int


CHECKS: dict[str, Check] = {}

#: Check groups: "package" runs from tests/test_blender_package.py, "render" from
#: tests/test_blender_render.py (each group in a Blender process of its own).
GROUPS = ("package", "render")


def check(*needs: str, groups: tuple[str, ...] = ("package",), rank: int = 0) -> Callable:
    """Register a check function under its name; ``needs`` must have passed earlier.

    Checks run in order of ``rank``, then definition: the disable and uninstall
    checks have a higher rank so they always come last.
    """

    def deco(func: Callable[[Session], None]) -> Callable[[Session], None]:
        name = func.__name__.removeprefix("check_")
        CHECKS[name] = Check(name, func, needs, frozenset(groups), rank)
        return func

    return deco


BOTH = ("package", "render")


# --------------------------------------------------------------------------- helpers


def bpy():
    import bpy as _bpy

    return _bpy


def addon(sub: str):
    """A module of the installed package, e.g. ``addon("cvr_addon.storage")``."""
    return importlib.import_module(f"{MODULE}.{sub}")


def core(sub: str):
    """A core module of the installed package; Skip if the package has none by that name."""
    try:
        return addon(f"core.{sub}")
    except ModuleNotFoundError as e:
        if e.name == f"{MODULE}.core.{sub}":
            raise Skip(f"core.{sub} is not in the package yet") from None
        raise


def reset() -> None:
    """Empty scene, add-ons untouched (read_factory_settings would disable them)."""
    bpy().ops.wm.read_homefile(use_empty=True)


def scene_state() -> dict:
    """Everything a failed import must leave unchanged."""
    b = bpy()
    return {
        "objects": sorted(o.name for o in b.data.objects),
        "meshes": sorted(m.name for m in b.data.meshes),
        "linked": sorted(o.name for o in b.context.scene.collection.all_objects),
        "orphan_meshes": sorted(m.name for m in b.data.meshes if m.users == 0),
        "images": sorted(i.name for i in b.data.images),
        "texts": sorted(t.name for t in b.data.texts),
    }


def expect(cond: bool, message: str) -> None:
    if not cond:
        raise AssertionError(message)


def close(a, b, tol: float = 1e-4) -> bool:
    return all(math.isclose(x, y, rel_tol=tol, abs_tol=tol) for x, y in zip(a, b, strict=True))


def sphere(n: int = 20):
    """A smooth synthetic volume (ball with a soft edge), float32 (n, n+2, n+4)."""
    import numpy as np

    z, y, x = np.meshgrid(
        np.linspace(-1, 1, n), np.linspace(-1, 1, n + 2), np.linspace(-1, 1, n + 4), indexing="ij"
    )
    r = np.sqrt(x * x + y * y + z * z)
    return (1000.0 * np.clip(1.2 - r, 0.0, 1.0)).astype(np.float32)


def psnr(a, b) -> float:
    import numpy as np

    a = a.astype(np.float64)
    mse = float(np.mean((a - b.astype(np.float64)) ** 2))
    peak = float(a.max() - a.min())
    return math.inf if mse == 0 else 10 * math.log10(peak * peak / mse)


def import_volume(**kw) -> set[str]:
    return bpy().ops.cvr.import_volume(**kw)


def only_new_object(before: dict):
    b = bpy()
    new = [o for o in b.data.objects if o.name not in before["objects"]]
    expect(len(new) == 1, f"expected one new object, got {[o.name for o in new]}")
    return new[0]


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def snapshot_settings(obj) -> dict:
    s = obj.cvr
    out = {}
    for name in SETTINGS_FIELDS:
        v = getattr(s, name)
        if name in ("shape", "spacing"):
            v = tuple(v)
        elif isinstance(v, bpy().types.ID):  # pointers: compare by name across reloads
            v = ("ID", v.name)
        out[name] = v
    return out


def _our_handlers() -> list:
    """``(list, function)`` of the app handlers that come from the add-on's package."""
    handlers = bpy().app.handlers
    return [
        (name, f)
        for name in HANDLER_LISTS
        for f in getattr(handlers, name)
        if getattr(f, "__module__", "").startswith(MODULE)
    ]


def expect_nothing_registered(when: str) -> None:
    b = bpy()
    for name in CLASS_NAMES:
        expect(not hasattr(b.types, name), f"bpy.types.{name} left {when}")
    for owner in ("Object", "Scene"):
        expect(not hasattr(getattr(b.types, owner), "cvr"), f"{owner}.cvr left {when}")
        props = getattr(b.types, owner).bl_rna.properties.keys()
        expect("cvr" not in props, f"{owner} RNA still has cvr {when}")
    expect(not _our_handlers(), f"app handlers left {when}: {_our_handlers()}")
    for op in OPERATORS:
        try:
            getattr(b.ops.cvr, op).get_rna_type()
        except KeyError:
            continue
        raise AssertionError(f"bpy.ops.cvr.{op} still exists {when}")


class FakeLayout:
    """Records layout calls and checks every ``prop`` names a real RNA property."""

    def __init__(self, calls: list | None = None) -> None:
        self.calls = [] if calls is None else calls
        self.use_property_split = False
        self.use_property_decorate = True
        self.active = True
        self.enabled = True

    def _child(self, *args, **kw) -> FakeLayout:
        return FakeLayout(self.calls)

    column = row = box = split = _child

    def prop(self, data, name: str, **kw) -> None:
        props = data.bl_rna.properties if hasattr(data, "bl_rna") else data.rna_type.properties
        expect(name in props.keys(), f"layout.prop: {type(data).__name__} has no '{name}'")
        self.calls.append(("prop", name))

    def label(self, text: str = "", **kw) -> None:
        self.calls.append(("label", text))

    def operator(self, idname: str, **kw) -> SimpleNamespace:
        self.calls.append(("operator", idname))
        return SimpleNamespace()

    def template_color_ramp(self, data, name: str, **kw) -> None:
        expect(name in data.bl_rna.properties.keys(), f"template_color_ramp: no '{name}'")
        self.calls.append(("color_ramp", name))

    def separator(self, **kw) -> None:
        pass


# ---------------------------------------------------------------------------- checks


@check(groups=BOTH)
def check_isolated(s: Session) -> None:
    """Blender's user folders are inside BLENDER_USER_RESOURCES, not the user's config."""
    b = bpy()
    root = Path(os.environ["BLENDER_USER_RESOURCES"]).resolve()
    for kind in ("CONFIG", "SCRIPTS", "EXTENSIONS"):
        p = Path(b.utils.user_resource(kind)).resolve()
        expect(root in p.parents or p == root, f"user {kind} folder {p} is outside {root}")


@check("isolated", groups=BOTH)
def check_install(s: Session) -> None:
    """Install the zip into the user_default repository and enable it."""
    import addon_utils

    b = bpy()
    t0 = time.perf_counter()
    result = b.ops.extensions.package_install_files(
        filepath=str(s.zip_path), repo=REPO_MODULE, enable_on_install=True
    )
    s.data["install_seconds"] = time.perf_counter() - t0
    expect(result == {"FINISHED"}, f"package_install_files returned {result}")
    loaded_default, loaded_state = addon_utils.check(MODULE)
    expect(loaded_default and loaded_state, f"{MODULE} is not enabled after install")
    expect(MODULE in b.context.preferences.addons, f"{MODULE} not in preferences.addons")
    ext_dir = Path(b.utils.user_resource("EXTENSIONS")) / REPO_MODULE / PKG_ID
    for rel in ("blender_manifest.toml", "__init__.py", "core/__init__.py", "cvr_addon/_core.py"):
        expect((ext_dir / rel).is_file(), f"{rel} missing from the installed package {ext_dir}")
    s.data["ext_dir"] = ext_dir


@check("install", groups=BOTH)
def check_registered(s: Session) -> None:
    """Operator, panel, file handler, menu entry and Object.cvr are registered."""
    b = bpy()
    classes = addon("cvr_addon.registration").CLASSES
    expect(tuple(c.__name__ for c in classes) == CLASS_NAMES, f"classes {classes}")
    for cls in classes:
        expect(cls.is_registered, f"{cls.__name__} is not registered")
    for name in CLASS_NAMES:
        if name not in PROPERTY_GROUPS:
            expect(hasattr(b.types, name), f"bpy.types.{name} is missing")
    s.data["classes"] = classes
    for op in OPERATORS:
        getattr(b.ops.cvr, op).get_rna_type()  # KeyError when the operator is missing
    expect(hasattr(b.types.Object, "cvr"), "bpy.types.Object.cvr is missing")
    expect(hasattr(b.types.Scene, "cvr"), "bpy.types.Scene.cvr is missing")
    scene_props = b.types.Scene.bl_rna.properties["cvr"].fixed_type.properties
    for name, kind in SCENE_FIELDS.items():
        expect(name in scene_props.keys(), f"CVRSceneSettings has no '{name}'")
        expect(
            scene_props[name].type == kind, f"CVRSceneSettings.{name} is {scene_props[name].type}"
        )
    expect(scene_props["output_path"].default == "//cvr_render.exr", "output default")
    ours = _our_handlers()
    expect(sorted(n for n, _f in ours) == sorted(HANDLER_LISTS), f"handlers registered: {ours}")
    expect(all(hasattr(f, "_bpy_persistent") for _n, f in ours), "handlers must be persistent")
    rop = b.ops.cvr.render.get_rna_type().properties
    expect(rop["filepath"].default == "//cvr_render.exr", "cvr.render filepath default")
    cop = b.ops.cvr.setup_compositing.get_rna_type().properties
    got = {i.identifier for i in cop["mode"].enum_items}
    expect(got == {"ALPHA_OVER", "Z_COMBINE"}, f"setup_compositing modes {got}")
    pointer = b.types.Object.bl_rna.properties["cvr"]
    expect(pointer.fixed_type.identifier == "CVRObjectSettings", "Object.cvr has the wrong type")
    props = pointer.fixed_type.properties
    for name, kind in SETTINGS_FIELDS.items():
        expect(name in props.keys(), f"CVRObjectSettings has no '{name}'")
        expect(props[name].type == kind, f"CVRObjectSettings.{name} is {props[name].type}")
    for name, items in SETTINGS_ENUMS.items():
        got = {i.identifier for i in props[name].enum_items}
        expect(got == items, f"CVRObjectSettings.{name} items {got} != {items}")
    expect(props["k"].hard_min == 0.0 and props["k"].default == 1.0, "k must be min 0, default 1")
    expect(props["source_path"].subtype == "FILE_PATH", "source_path must be a FILE_PATH")
    expect(props["sidecar_path"].subtype == "FILE_PATH", "sidecar_path must be a FILE_PATH")
    op = b.ops.cvr.import_volume.get_rna_type().properties
    for name in (
        "filepath",
        "filter_glob",
        "block",
        "psnr",
        "bits",
        "pad",
        "raw_shape",
        "raw_dtype",
        "raw_endian",
        "storage",
        "files",
        "directory",
    ):
        expect(name in op.keys(), f"cvr.import_volume has no '{name}' property")
    expect(
        (op["block"].hard_min, op["block"].hard_max, op["block"].default) == (2, 64, 8),
        "block must be 2..64, default 8",
    )
    expect(op["psnr"].default == 45.0, "psnr default must be 45 dB")
    funcs = b.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    mine = [f for f in funcs if getattr(f, "__module__", "").startswith(MODULE)]
    expect(len(mine) == 1, f"expected one File > Import entry from {MODULE}, got {mine}")
    layout = FakeLayout()
    mine[0](SimpleNamespace(layout=layout), b.context)
    expect(("operator", "cvr.import_volume") in layout.calls, "menu entry must call the operator")
    fh = b.types.CVR_FH_import_volume
    exts = set(fh.bl_file_extensions.split(";"))
    for ext in (".cvr", ".nrrd", ".nhdr", ".nii", ".nii.gz", ".mrc", ".tif", ".npy", ".raw"):
        expect(ext in exts, f"file handler does not accept {ext}")
    expect(fh.bl_import_operator == "cvr.import_volume", "file handler must use the importer")
    view3d, editor = SimpleNamespace(type="VIEW_3D"), SimpleNamespace(type="TEXT_EDITOR")
    expect(fh.poll_drop(SimpleNamespace(area=view3d)), "drops onto the 3D viewport refused")
    expect(not fh.poll_drop(SimpleNamespace(area=editor)), "drops onto a text editor accepted")
    expect("core" not in sys.modules, "the package imported the top-level 'core', not its own")


@check("install")
def check_panel(s: Session) -> None:
    """The panel shows only for CVR objects and draws only real properties."""
    b = bpy()
    reset()
    panel = b.types.CVR_PT_compressed_volume
    expect(
        panel.bl_space_type == "PROPERTIES" and panel.bl_context == "object",
        "panel must be in the Properties editor's Object tab",
    )
    expect(panel.bl_label == "Compressed Volume", f"panel label is {panel.bl_label!r}")
    mesh = b.data.meshes.new("plain")
    obj = b.data.objects.new("plain", mesh)
    expect(not panel.poll(SimpleNamespace(object=obj)), "panel shown for a plain object")
    expect(not panel.poll(SimpleNamespace(object=None)), "panel shown with no object")
    obj.cvr.is_cvr = True
    expect(panel.poll(SimpleNamespace(object=obj)), "panel hidden for a CVR object")
    scene = b.context.scene
    for storage in ("EMBEDDED", "SIDECAR"):
        obj.cvr.storage = storage
        layout = FakeLayout()
        panel.draw(SimpleNamespace(layout=layout), SimpleNamespace(object=obj, scene=scene))
        drawn = {name for kind, name in layout.calls if kind == "prop"}
        for name in ("method", "transfer_function", "k", "quality", "render_with_scene"):
            expect(name in drawn, f"panel does not draw '{name}'")
        expect(("sidecar_path" in drawn) == (storage == "SIDECAR"), "sidecar path shown wrongly")
        ops = {name for kind, name in layout.calls if kind == "operator"}
        for op in ("cvr.render", "cvr.setup_compositing", "cvr.build_preview"):
            expect(op in ops, f"panel has no {op} button")
        labels = " | ".join(name for kind, name in layout.calls if kind == "label")
        for text in ("ratio", "PSNR", "Source"):
            expect(text in labels, f"panel does not show {text!r}: {labels}")
        # Bytes inside the .blend are not "on disk"; a sidecar's are.
        on_disk = "Size on disk" in labels
        expect(on_disk == (storage == "SIDECAR"), f"{storage}: size label wrong: {labels}")
        if storage == "EMBEDDED":
            expect("inside the .blend" in labels, f"embedded size not shown: {labels}")
    # A sidecar that is not there is a message, not a traceback.
    obj.cvr.sidecar_path = str(s.scratch / "no_such_sidecar.cvr")
    layout = FakeLayout()
    panel.draw(SimpleNamespace(layout=layout), SimpleNamespace(object=obj, scene=scene))
    labels = [name for kind, name in layout.calls if kind == "label"]
    expect(
        any("Sidecar file not found" in t for t in labels), f"no missing-sidecar message {labels}"
    )
    # The colour ramp transfer function gets a ramp and Blender's ColorRamp widget.
    obj.cvr.storage = "EMBEDDED"
    obj.cvr.transfer_function = "TABLE"
    expect(obj.cvr.ramp is not None and obj.cvr.ramp.use_color_ramp, "no colour ramp created")
    layout = FakeLayout()
    panel.draw(SimpleNamespace(layout=layout), SimpleNamespace(object=obj, scene=scene))
    expect(("color_ramp", "color_ramp") in layout.calls, "the ColorRamp widget is not drawn")
    layer_panel = b.types.CVR_PT_volume_layer
    expect(layer_panel.bl_context == "render", "CVR Volume Layer panel must be in the Render tab")
    scene.camera = None
    scene.cvr.last_error = "something failed"
    layout = FakeLayout()
    layer_panel.draw(SimpleNamespace(layout=layout), SimpleNamespace(scene=scene))
    drawn = {name for kind, name in layout.calls if kind == "prop"}
    want = {
        "output_path",
        "write_png",
        "resample_magnified",
        "compositing_mode",
        "layer_with_scene",
    }
    expect(want <= drawn, f"layer panel draws {drawn}")
    labels = [name for kind, name in layout.calls if kind == "label"]
    expect("something failed" in labels and "The scene has no camera" in labels, f"{labels}")
    scene.cvr.last_error = ""
    op_cls = b.types.CVR_OT_import_volume
    props = b.ops.cvr.import_volume.get_rna_type()
    fake_op = SimpleNamespace(
        layout=FakeLayout(),
        bl_rna=props,
        filepath="x.raw",
        rate_mode="BITS",
        auto_pad=False,
    )
    op_cls.draw(fake_op, b.context)
    drawn = {name for kind, name in fake_op.layout.calls if kind == "prop"}
    for name in (
        "block",
        "bits",
        "pad",
        "raw_shape",
        "raw_dtype",
        "raw_endian",
        "raw_offset",
        "unit",
        "storage",
    ):
        expect(name in drawn, f"import options do not draw '{name}'")


#: The CT head's box in metres: 64 x 64 x 93 voxels of 3.2 x 3.2 x 1.5 mm.
HEADSQ_METRES = (64 * 3.2e-3, 64 * 3.2e-3, 93 * 1.5e-3)


@check("install")
def check_import_units(s: Session) -> None:
    """The import's spacing unit: millimetres by default for NRRD, the other choices, and
    files without a unit (.npy) taken as stored."""
    import numpy as np

    path = headsq_path()
    if not path.is_file():
        raise Skip(f"sample data not found: {path} (set CVR_SHARED_DATA)")
    b = bpy()
    want = {
        "AUTO": HEADSQ_METRES,
        "MILLIMETRE": HEADSQ_METRES,
        "METRE": tuple(1000 * v for v in HEADSQ_METRES),
        "AS_STORED": tuple(1000 * v for v in HEADSQ_METRES),
        "MICROMETRE": tuple(1e-3 * v for v in HEADSQ_METRES),
    }
    for unit, dims in want.items():
        reset()
        expect(import_volume(filepath=str(path), unit=unit, block=16) == {"FINISHED"}, unit)
        obj = b.data.objects["quarter"]
        expect(close(obj.dimensions, dims, 1e-4 * max(dims)), f"{unit}: {obj.dimensions[:]}")
    # The scene's unit scale: 1 scene unit = 1 cm gives a box 100 times as many units.
    reset()
    b.context.scene.unit_settings.scale_length = 0.01
    expect(import_volume(filepath=str(path), block=16) == {"FINISHED"}, "cm scene import")
    dims = b.data.objects["quarter"].dimensions
    expect(close(dims, [100 * v for v in HEADSQ_METRES], 1e-3), f"cm scene: {dims[:]}")
    reset()
    npy = s.scratch / "units_ball.npy"
    np.save(npy, sphere(12))
    expect(import_volume(filepath=str(npy), block=4) == {"FINISHED"}, "npy import")
    expect(close(b.data.objects["units_ball"].dimensions, (16, 14, 12)), "npy not as stored")


@check("install")
def check_import_headsq(s: Session) -> None:
    """The CT head through bpy.ops.cvr.import_volume: box, size, stored bytes decode."""
    path = headsq_path()
    if not path.is_file():
        raise Skip(f"sample data not found: {path} (set CVR_SHARED_DATA)")
    codec, cvrfile, io_formats = (
        core("codec"),
        core("format.cvrfile"),
        core("io.formats"),
    )
    storage = addon("cvr_addon.storage")
    b = bpy()
    reset()
    before = scene_state()
    t0 = time.perf_counter()
    result = import_volume(filepath=str(path))
    s.data["import_seconds"] = time.perf_counter() - t0
    expect(result == {"FINISHED"}, f"import returned {result}")
    obj = only_new_object(before)
    expect(obj.name == "quarter", f"object is named {obj.name!r}")
    expect(b.context.view_layer.objects.active == obj and obj.select_get(), "not active/selected")
    expect(obj.type == "MESH" and obj.display_type in ("WIRE", "BOUNDS"), "not a wire box mesh")
    expect(len(obj.data.vertices) == 8 and len(obj.data.edges) == 12, "not an 8-vertex wire box")
    expect(len(obj.data.polygons) == 0 and not obj.hide_render, "the box must be a bare frame")
    # NRRD spacing is in millimetres: 1 mm = 0.001 m by default (the object's scale).
    expect(close(obj.dimensions, HEADSQ_METRES), f"dimensions {obj.dimensions[:]}")
    expect(close(obj.scale, (1e-3,) * 3, 1e-9), f"scale {obj.scale[:]}")
    xs = [v.co for v in obj.data.vertices]
    centre = [sum(c[i] for c in xs) / 8 for i in range(3)]
    expect(close(centre, (0, 0, 0)), f"box not centred at the object origin: {centre}")
    expect(close(obj.location, b.context.scene.cursor.location), "not placed at the 3D cursor")
    st = obj.cvr
    expect(st.is_cvr and st.storage == "EMBEDDED", "not an embedded CVR object")
    expect(tuple(st.shape) == (93, 64, 64), f"shape {tuple(st.shape)}")
    expect(close(st.spacing, (1.5, 3.2, 3.2)), f"spacing {tuple(st.spacing)}")
    expect(st.block == 8, f"block {st.block}")
    expect(Path(st.source_path) == path, f"source_path {st.source_path}")
    expect(st.psnr >= 45.0 - 1e-6, f"measured PSNR {st.psnr} below the 45 dB target")
    expect(storage.PAYLOAD_KEY in obj.data.keys(), "bytes are not on the mesh")
    expect(storage.PAYLOAD_KEY not in obj.keys(), "bytes must not be on the Object")
    data = storage.payload_bytes(obj)
    expect(st.compressed_bytes == len(data), f"compressed_bytes {st.compressed_bytes}")
    expect(st.raw_bytes == 93 * 64 * 64 * 2, f"raw_bytes {st.raw_bytes}")
    cv = cvrfile.from_bytes(data)
    decoded = codec.decode(cv)
    original = io_formats.read(path).data
    expect(decoded.shape == original.shape == (93, 64, 64), f"decoded shape {decoded.shape}")
    p = psnr(original, decoded)
    expect(p >= 45.0 - 1e-6 and math.isclose(p, st.psnr, abs_tol=0.01), f"decoded PSNR {p}")
    s.data["headsq"] = {"sha": sha(data), "settings": snapshot_settings(obj), "psnr": p}


@check("import_headsq")
def check_save_reload(s: Session) -> None:
    """Save the .blend, clear, reopen: object, settings and bytes are all still there."""
    b = bpy()
    storage, cvrfile, codec = (
        addon("cvr_addon.storage"),
        core("format.cvrfile"),
        core("codec"),
    )
    blend = s.scratch / "headsq.blend"
    b.ops.wm.save_as_mainfile(filepath=str(blend))
    reset()
    expect("quarter" not in b.data.objects, "reset did not clear the scene")
    b.ops.wm.open_mainfile(filepath=str(blend))
    obj = b.data.objects.get("quarter")
    expect(obj is not None, "object missing after reload")
    expect(snapshot_settings(obj) == s.data["headsq"]["settings"], "settings changed on reload")
    data = storage.payload_bytes(obj)
    expect(sha(data) == s.data["headsq"]["sha"], "stored bytes changed on reload")
    decoded = codec.decode(cvrfile.from_bytes(data))
    expect(decoded.shape == (93, 64, 64), "reloaded volume does not decode")
    expect(close(obj.dimensions, HEADSQ_METRES), "dimensions changed")


@check("install")
def check_import_cvr_file(s: Session) -> None:
    """A .cvr input is loaded as it is (the stored bytes are the file's), not re-encoded."""
    codec, cvrfile, volume = core("codec"), core("format.cvrfile"), core("volume")
    storage = addon("cvr_addon.storage")
    reset()
    vol = volume.as_volume(sphere(), spacing=(2.0, 1.0, 0.5))
    cv = codec.encode(vol, codec.EncodeSettings(block=4, psnr=50.0))
    path = s.scratch / "ball.cvr"
    cvrfile.write(path, cv)
    before = scene_state()
    expect(import_volume(filepath=str(path), block=16) == {"FINISHED"}, "import failed")
    obj = only_new_object(before)
    expect(storage.payload_bytes(obj) == path.read_bytes(), "a .cvr input was re-encoded")
    expect(obj.cvr.block == 4, "block must come from the file, not the operator")
    n0, n1, n2 = vol.shape
    expect(close(obj.dimensions, (n2 * 0.5, n1 * 1.0, n0 * 2.0)), f"dims {obj.dimensions[:]}")


@check("install")
def check_import_raw(s: Session) -> None:
    """Headerless raw with shape, dtype and byte order from the operator."""
    import numpy as np

    codec, cvrfile = core("codec"), core("format.cvrfile")
    storage = addon("cvr_addon.storage")
    reset()
    arr = (sphere(12) - 300).astype(">i2")
    path = s.scratch / "ball_12x14x16.raw"
    path.write_bytes(arr.tobytes())
    before = scene_state()
    result = import_volume(
        filepath=str(path),
        raw_shape=arr.shape,
        raw_dtype="int16",
        raw_endian="big",
        rate_mode="BITS",
        bits=10,
        block=4,
    )
    expect(result == {"FINISHED"}, f"import returned {result}")
    obj = only_new_object(before)
    expect(tuple(obj.cvr.shape) == arr.shape, f"shape {tuple(obj.cvr.shape)}")
    expect(close(obj.dimensions, (16, 14, 12)), f"dims {obj.dimensions[:]}")
    decoded = codec.decode(cvrfile.from_bytes(storage.payload_bytes(obj)))
    p = psnr(arr.astype(np.float32), decoded)
    expect(p > 30, f"raw volume decodes to {p:.1f} dB (byte order or axes wrong?)")
    # A foreign header before the voxels: skipped with the dialog's Header Bytes.
    headed = s.scratch / "headed_12x14x16.raw"
    headed.write_bytes(b"H" * 64 + arr.tobytes())
    kw = {"raw_shape": arr.shape, "raw_dtype": "int16", "raw_endian": "big", "block": 4}
    expect(import_volume(filepath=str(headed), raw_offset=64, **kw) == {"FINISHED"}, "offset")
    decoded = codec.decode(
        cvrfile.from_bytes(storage.payload_bytes(bpy().data.objects["headed_12x14x16"]))
    )
    expect(psnr(arr.astype(np.float32), decoded) > 30, "header bytes not skipped")
    # A size mismatch names the dialog's fields, not the core's keyword names.
    try:
        import_volume(filepath=str(headed), **kw)
    except RuntimeError as e:
        msg = str(e)
        expect("Header Bytes" in msg and "raw_offset" not in msg, f"message: {msg}")
        expect("raw_shape" not in msg and "Raw Shape" in msg, f"message: {msg}")
    else:
        raise AssertionError("a raw file of the wrong size was imported")


@check("install")
def check_import_failures(s: Session) -> None:
    """Bad inputs raise RuntimeError (ERROR report) and leave the scene unchanged."""
    import numpy as np

    b = bpy()
    reset()
    mesh = b.data.meshes.new("keep")
    b.context.scene.collection.objects.link(b.data.objects.new("keep", mesh))
    good = s.scratch / "good.npy"
    np.save(good, sphere(8))
    bad_nrrd = s.scratch / "bad.nrrd"
    bad_nrrd.write_bytes(b"this is not a NRRD header\n\x00\x01\x02")
    bad_cvr = s.scratch / "bad.cvr"
    bad_cvr.write_bytes(b"\x89CVR\r\n\x1a\n" + b"\x00" * 50)
    short_raw = s.scratch / "short.raw"
    short_raw.write_bytes(b"\x00" * 100)
    cases = {
        "garbage NRRD": dict(filepath=str(bad_nrrd)),
        "damaged .cvr": dict(filepath=str(bad_cvr)),
        "missing file": dict(filepath=str(s.scratch / "missing.nrrd")),
        "no file": dict(),
        "raw of the wrong size": dict(filepath=str(short_raw), raw_shape=(4, 4, 4)),
        "unknown type": dict(filepath=str(s.scratch / "bad.nrrd.txt")),
        "sidecar, unsaved .blend": dict(filepath=str(good), storage="SIDECAR"),
        # the first file succeeds, the second fails: the first must be rolled back
        "second of two files": dict(
            directory=str(s.scratch),
            files=[{"name": "good.npy"}, {"name": "bad.nrrd"}],
            filepath=str(good),
        ),
    }
    (s.scratch / "bad.nrrd.txt").write_text("x")
    files_before = sorted(p.name for p in s.scratch.iterdir())
    for label, kw in cases.items():
        before = scene_state()
        try:
            import_volume(**kw)
        except RuntimeError as e:
            expect("Cannot import" in str(e), f"{label}: unexpected message {e}")
        else:
            raise AssertionError(f"{label}: the import did not fail")
        expect(scene_state() == before, f"{label}: the scene changed: {scene_state()}")
        expect(
            sorted(p.name for p in s.scratch.iterdir()) == files_before,
            f"{label}: files were left behind",
        )
    expect(import_volume(filepath=str(good)) == {"FINISHED"}, "a good import failed afterwards")


@check("install")
def check_sidecar(s: Session) -> None:
    """SIDECAR storage writes //name.cvr beside the .blend; it reloads and decodes."""
    import numpy as np

    b = bpy()
    storage, codec, cvrfile = (
        addon("cvr_addon.storage"),
        core("codec"),
        core("format.cvrfile"),
    )
    reset()
    folder = s.scratch / "sidecar"
    folder.mkdir()
    blend = folder / "scene.blend"
    b.ops.wm.save_as_mainfile(filepath=str(blend))
    src = s.scratch / "orb.npy"
    np.save(src, sphere(10))
    names = []
    for _ in range(2):
        before = scene_state()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            expect(import_volume(filepath=str(src), storage="SIDECAR") == {"FINISHED"}, "failed")
        expect(not caught, f"warnings: {[str(w.message) for w in caught]}")
        obj = only_new_object(before)
        expect(obj.cvr.storage == "SIDECAR", "storage not recorded")
        expect(not storage.has_embedded(obj.data), "sidecar object also embeds its bytes")
        names.append(obj.cvr.sidecar_path)
    expect(names == ["//orb.cvr", "//orb.001.cvr"], f"sidecar paths {names}")
    for n in names:
        expect((folder / n[2:]).is_file(), f"{n} was not written")
    # A .cvr input is referenced where it is, relative to the .blend; no copy is written.
    ext = s.scratch / "ext.cvr"
    cvrfile.write(ext, cvrfile.from_bytes(storage.payload_bytes(obj)))
    files = sorted(folder.iterdir())
    before = scene_state()
    expect(import_volume(filepath=str(ext), storage="SIDECAR") == {"FINISHED"}, "failed")
    ext_obj = only_new_object(before)
    expect(ext_obj.cvr.sidecar_path == "//../ext.cvr", f"got {ext_obj.cvr.sidecar_path}")
    expect(sorted(folder.iterdir()) == files, "a sidecar copy of a .cvr input was written")
    b.ops.wm.save_mainfile()
    reset()
    b.ops.wm.open_mainfile(filepath=str(blend))
    obj = b.data.objects["orb"]
    data = storage.payload_bytes(obj)
    expect(data == (folder / "orb.cvr").read_bytes(), "sidecar bytes differ")
    expect(codec.decode(cvrfile.from_bytes(data)).shape == (10, 12, 14), "sidecar decode")
    expect(storage.payload_bytes(b.data.objects["ext"]) == ext.read_bytes(), ".cvr reference")
    (folder / "orb.cvr").unlink()
    try:
        storage.payload_bytes(obj)
    except addon("core.errors").CvrInputError as e:
        expect("orb.cvr" in str(e), f"message does not name the sidecar: {e}")
    else:
        raise AssertionError("a missing sidecar was not reported")
    # A .blend may name a FIFO (reading it would hang Blender) or a device (endless):
    # both are refused at once, without opening them.
    fifo = folder / "pipe.cvr"
    os.mkfifo(fifo)
    for path, kind in ((str(fifo), "FIFO"), ("/dev/zero", "device")):
        obj.cvr.sidecar_path = path
        for read in (storage.payload_bytes, storage.payload_key):
            start = time.perf_counter()
            try:
                read(obj)
            except addon("core.errors").CvrInputError as e:
                expect(kind in str(e) and "regular file" in str(e), f"{kind} sidecar: {e}")
            else:
                raise AssertionError(f"a {kind} sidecar was read")
            expect(time.perf_counter() - start < 5, f"a {kind} sidecar took long to refuse")
    fifo.unlink()


def drive_job(job, timeout: float = 300.0) -> str:
    """Start ``job`` and poll ``step()`` as the import's modal timer does, until it ends."""
    job.start()
    deadline = time.monotonic() + timeout
    while (state := job.step()) == "RUNNING":
        expect(time.monotonic() < deadline, f"the import job still runs after {timeout} s")
        time.sleep(0.01)
    return state


@check("install")
def check_import_job(s: Session) -> None:
    """The background import's job, driven as its timer does: progress from 0 to 1, then the
    same object as the synchronous import; a scripted call with run_in_background set still
    runs synchronously here (no event loop)."""
    import numpy as np

    b = bpy()
    storage, pipeline = addon("cvr_addon.storage"), addon("cvr_addon.pipeline")
    jobs, op = addon("cvr_addon.import_job"), addon("cvr_addon.import_operator")
    src = s.scratch / "job_ball.npy"
    np.save(src, sphere(40))
    reset()
    expect(import_volume(filepath=str(src), block=4, psnr=40.0) == {"FINISHED"}, "sync import")
    sync = b.context.active_object

    def facts(o) -> tuple:
        """What must match; the stored header's encode_seconds (and so the byte count) vary."""
        cv = core("format.cvrfile").from_bytes(storage.payload_bytes(o))
        settings = {k: v for k, v in snapshot_settings(o).items() if k != "compressed_bytes"}
        return sha(core("codec").decode(cv).tobytes()), settings, tuple(o.scale)

    want = facts(sync)
    name = sync.name
    reset()
    seen: list[tuple[float, str]] = []
    req = pipeline.ImportRequest(path=str(src), block=4, psnr=40.0)
    job = jobs.ImportJob([req], on_progress=lambda f, m: seen.append((f, m)))
    before = scene_state()
    expect(drive_job(job) == jobs.DONE, f"job ended {job.step()}: {job.error}")
    expect(scene_state() == before, "the job touched the scene before it was finished")
    fractions = [f for f, _m in seen]
    expect(len(seen) >= 3 and fractions == sorted(fractions), f"progress {seen}")
    expect(fractions[0] <= 0.05 and fractions[-1] == 1.0, f"progress {fractions}")
    expect(job.progress == (1.0, "done"), f"final progress {job.progress}")
    line = op.status_line(job)
    expect("job_ball" in line and "100%" in line and "Esc" in line, f"status line {line!r}")
    made = op.add_volume_objects(b.context, job.results, "EMBEDDED", "AUTO")
    expect(len(made) == 1 and b.context.active_object == made[0], f"objects {made}")
    obj = made[0]
    expect(obj.select_get() and obj.name == name, f"object {obj.name}")
    got = facts(obj)
    expect(got == want, f"the job's object differs from the synchronous one: {got} != {want}")
    reset()
    result = import_volume(filepath=str(src), block=4, psnr=40.0, run_in_background=True)
    expect(result == {"FINISHED"}, f"run_in_background without a window: {result}")
    expect(facts(b.context.active_object) == want, "run_in_background changed the import")


@check("install")
def check_import_job_cancel(s: Session) -> None:
    """Cancelling the background import during encoding, or after its work is done but
    before the objects are made, leaves the scene and the folder as they were."""
    import numpy as np

    b = bpy()
    pipeline, jobs = addon("cvr_addon.pipeline"), addon("cvr_addon.import_job")
    op = addon("cvr_addon.import_operator")
    errors = core("errors")
    folder = s.scratch / "job_cancel"
    folder.mkdir()
    reset()
    b.ops.wm.save_as_mainfile(filepath=str(folder / "scene.blend"))
    src = folder / "job_orb.npy"
    np.save(src, sphere(48))
    files = sorted(folder.iterdir())
    before = scene_state()
    req = pipeline.ImportRequest(path=str(src), block=4)
    holder: list = []

    def cancel_midway(fraction: float, message: str) -> None:
        if fraction > 0.1 and not holder[0].cancel_requested:
            holder[0].cancel()
            holder.append(message)

    job = jobs.ImportJob([req], on_progress=cancel_midway)
    holder.append(job)
    expect(drive_job(job) == jobs.CANCELLED, f"job ended {job.step()}: {job.error}")
    expect(len(holder) == 2, "the job was never cancelled")
    expect(isinstance(job.error, errors.CvrCancelled), f"error {job.error!r}")
    expect(job.progress[0] < 1.0, f"a job cancelled at {holder[1]!r} ran to the end")
    expect("cancelling" in op.status_line(job), op.status_line(job))
    try:
        handed = job.results
    except RuntimeError:
        handed = None
    expect(handed is None, "a cancelled job handed out results")
    late = jobs.ImportJob([req])
    expect(drive_job(late) == jobs.DONE, f"job ended {late.step()}")
    late.cancel()
    expect(late.step() == jobs.CANCELLED, "cancel after the work did not cancel the import")
    expect(scene_state() == before, "a cancelled import changed the scene")
    expect(sorted(folder.iterdir()) == files, f"files left: {sorted(folder.iterdir())}")
    # The same job, not cancelled, writes its sidecar only when the objects are made.
    done = jobs.ImportJob([req])
    expect(drive_job(done) == jobs.DONE, f"job ended {done.step()}")
    expect(sorted(folder.iterdir()) == files, "the job wrote files before it was finished")
    op.add_volume_objects(b.context, done.results, "SIDECAR", "AUTO")
    expect((folder / "job_orb.cvr").is_file(), "no sidecar after the job's objects were made")


@check("install")
def check_import_modal(s: Session) -> None:
    """The import operator's modal handler fed timer and Esc events, as Blender's event loop
    would (background Blender has none to start it): it passes other events through, follows
    the job, ends CANCELLED with nothing added after Esc and FINISHED with the object."""
    import numpy as np

    b = bpy()
    pipeline, jobs = addon("cvr_addon.pipeline"), addon("cvr_addon.import_job")
    op_class = addon("cvr_addon.import_operator").CVR_OT_import_volume

    class Operator:  # the operator instance: its properties, report() and the real methods
        storage, unit = "EMBEDDED", "AUTO"
        modal, _end_job, _finish = op_class.modal, op_class._end_job, op_class._finish

        def __init__(self, job) -> None:
            wm = b.context.window_manager
            self._job, self._timer, self.reports = job, wm.event_timer_add(0.1), []
            job.start()
            wm.progress_begin(0, 1000)

        def report(self, kind: set, text: str) -> None:
            self.reports.append((set(kind), text))

    def event(kind: str, value: str = "NOTHING") -> SimpleNamespace:
        return SimpleNamespace(type=kind, value=value)  # what bpy.types.Event has (no .timer)

    def run(operator, esc_at: float | None = None) -> set[str]:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if esc_at is not None and operator._job.progress[0] >= esc_at:
                got = operator.modal(b.context, event("ESC", "PRESS"))
                expect(got == {"RUNNING_MODAL"}, f"Esc returned {got}")
                esc_at = None
            expect(operator.modal(b.context, event("MOUSEMOVE")) == {"PASS_THROUGH"}, "mouse")
            got = operator.modal(b.context, event("TIMER"))
            if got != {"PASS_THROUGH"}:
                expect(operator._timer is None, "the job's timer was not removed")
                return got
            time.sleep(0.01)
        raise AssertionError("the modal import did not end")

    src = s.scratch / "modal_ball.npy"
    np.save(src, sphere(48))
    reset()
    before = scene_state()
    req = pipeline.ImportRequest(path=str(src), block=4)
    cancelled = Operator(jobs.ImportJob([req]))
    expect(run(cancelled, esc_at=0.1) == {"CANCELLED"}, "Esc did not cancel the import")
    expect(cancelled.reports == [({"WARNING"}, "Import cancelled: nothing was added")], "report")
    expect(scene_state() == before, "a cancelled modal import changed the scene")
    missing = Operator(jobs.ImportJob([pipeline.ImportRequest(path=str(s.scratch / "no.npy"))]))
    expect(run(missing) == {"CANCELLED"}, "a missing file did not cancel the import")
    expect([k for k, _t in missing.reports] == [{"ERROR"}], f"reports {missing.reports}")
    expect("Cannot import no.npy: no such file" in missing.reports[0][1], missing.reports[0][1])
    done = Operator(jobs.ImportJob([req]))
    expect(run(done) == {"FINISHED"}, "the modal import did not finish")
    obj = only_new_object(before)
    expect(b.context.active_object == obj and obj.name == "modal_ball", f"object {obj.name}")
    expect([k for k, _t in done.reports] == [{"INFO"}], f"reports {done.reports}")


@check("install")
def check_preview_follows_transfer(s: Session) -> None:
    """The viewport proxy of the 256^3 bonsai follows transfer function and k changes (the
    update is timed); its grids are the proxy of the subcube means, its old files removed."""
    import numpy as np

    b = bpy()
    src = headsq_path().parents[1] / "bonsai" / "bonsai.npy"
    if not src.is_file():
        raise Skip(f"sample data not found: {src} (set CVR_SHARED_DATA)")
    preview, pg = addon("cvr_addon.preview"), addon("cvr_addon.preview_grid")
    vdb = preview.openvdb_module()
    if vdb is None:
        raise Skip("Blender's openvdb module cannot be imported here")
    reset()
    folder = s.scratch / "proxy"
    folder.mkdir()
    b.ops.wm.save_as_mainfile(filepath=str(folder / "proxy.blend"))
    expect(import_volume(filepath=str(src)) == {"FINISHED"}, "bonsai import failed")
    obj = b.context.active_object
    cv = addon("cvr_addon.storage").load_compressed(obj)
    t0 = time.perf_counter()
    expect(b.ops.cvr.build_preview() == {"FINISHED"}, "build_preview failed")
    s.data["preview_256_build_seconds"] = time.perf_counter() - t0
    vol = preview.previews_of(obj)[0].data
    dc, voxel = pg.mean_grid(cv), float(np.mean(cv.spacing))
    tfs = addon("cvr_addon.transfer_ramp")
    seconds = []
    for kind, k in (("EXPONENTIAL", 0.5), ("EXPONENTIAL", 4.0), ("LINEAR", 2.0), ("XRAY", 3.0)):
        t0 = time.perf_counter()
        obj.cvr.transfer_function, obj.cvr.k = kind, k  # each assignment updates the proxy
        seconds.append(time.perf_counter() - t0)
        want = pg.proxy_grids(dc, tfs.transfer_function(obj), voxel)
        for name in ("density", "emission"):
            got = vdb_grid(vdb, vol, name, dc.shape)
            axes = (2, 1, 0, 3) if name == "emission" else (2, 1, 0)
            expect(np.allclose(got, want[name].transpose(axes)), f"{kind} k={k}: {name} grid")
    obj.cvr.transfer_function, obj.cvr.k = "TABLE", 1.0
    for stop in (1, 2):  # a stop's colour edited in the ramp: no property update fires
        t0 = time.perf_counter()
        obj.cvr.ramp.color_ramp.elements[stop].color = (0.1, 0.9, 0.2, 0.5)
        b.context.view_layer.update()  # the depsgraph update the viewport would make
        seconds.append(time.perf_counter() - t0)
        want = pg.proxy_grids(dc, tfs.transfer_function(obj), voxel)["emission"]
        got = vdb_grid(vdb, vol, "emission", dc.shape)
        expect(np.allclose(got, want.transpose(2, 1, 0, 3)), f"ramp stop {stop}: emission grid")
    generation = vol["cvr_generation"]
    b.context.view_layer.update()
    expect(vol["cvr_generation"] == generation, "an update without a ramp edit rebuilt the proxy")
    expect(vol.grids[vol.grids.active_index].name == "density", "active grid after updates")
    files = sorted(p.name for p in folder.glob("*.vdb"))
    expect(files == [Path(vol.filepath).name], f"preview files left: {files}")
    s.data["preview_256_update_seconds"] = max(seconds)
    expect(max(seconds) < 1.0, f"a proxy update of a 256^3 volume took {max(seconds):.2f} s")


@check("install")
def check_large_payload(s: Session) -> None:
    """Embedded bytes beyond Blender's 16 MiB bytes-property limit survive save/reload."""
    b = bpy()
    storage = addon("cvr_addon.storage")
    errors = addon("core.errors")
    reset()
    data = os.urandom(40 * 2**20 + 123)
    mesh = b.data.meshes.new("big")
    mesh.use_fake_user = True
    t0 = time.perf_counter()
    storage.embed(mesh, data)
    got = storage.embedded_bytes(mesh)
    s.data["embed_40mb_seconds"] = time.perf_counter() - t0
    expect(got == data, "40 MiB embedded bytes changed in memory")
    blend = s.scratch / "big.blend"
    b.ops.wm.save_as_mainfile(filepath=str(blend))
    reset()
    b.ops.wm.open_mainfile(filepath=str(blend))
    mesh = b.data.meshes["big"]
    expect(storage.embedded_bytes(mesh) == data, "40 MiB embedded bytes changed on reload")
    group = mesh[storage.PAYLOAD_KEY]
    first = next(k for k in group.keys() if k.isdigit())
    group[first] = b"x" + group[first][1:]
    try:
        storage.embedded_bytes(mesh)
    except errors.CvrFormatError:
        pass
    else:
        raise AssertionError("a damaged embedded chunk was not detected")


@check("install")
def check_register_rollback(s: Session) -> None:
    """A failure during register() unregisters what it did and re-raises."""
    b = bpy()
    reg = addon("cvr_addon.registration")
    reg.unregister()
    expect(not hasattr(b.types.Object, "cvr"), "unregister left Object.cvr")
    saved = reg.MENUS
    reg.MENUS = (*saved, ("CVR_MT_no_such_menu", saved[0][1]))
    try:
        reg.register()
    except AttributeError:
        pass
    else:
        raise AssertionError("register() swallowed a registration error")
    finally:
        reg.MENUS = saved
    for cls in reg.CLASSES:
        expect(not cls.is_registered, f"{cls.__name__} left registered after a failed register")
    expect(not hasattr(b.types.Object, "cvr"), "Object.cvr left after a failed register")
    expect(not hasattr(b.types.Scene, "cvr"), "Scene.cvr left after a failed register")
    expect(not _our_handlers(), "handlers left after a failed register")
    funcs = b.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    expect(saved[0][1] not in funcs, "menu entry left after a failed register")
    reg.register()
    expect(
        hasattr(b.types.Object, "cvr") and hasattr(b.types, "CVR_OT_import_volume"),
        "register() after a rollback did not register",
    )
    expect(len(_our_handlers()) == len(HANDLER_LISTS), "handlers not registered again")


@check("registered", groups=BOTH, rank=1)
def check_disable_enable(s: Session) -> None:
    """Disabling unregisters everything (classes, pointers, handler); enabling registers it."""
    import addon_utils

    b = bpy()
    b.ops.preferences.addon_disable(module=MODULE)
    expect(not any(addon_utils.check(MODULE)), "still enabled after addon_disable")
    expect_nothing_registered("after disable")
    b.ops.preferences.addon_enable(module=MODULE)
    expect(all(addon_utils.check(MODULE)), "not enabled again")
    expect(hasattr(b.types.Object, "cvr"), "Object.cvr missing after enable")
    expect(len(_our_handlers()) == len(HANDLER_LISTS), f"after enable: {_our_handlers()}")
    reset()
    path = s.scratch / "again.npy"
    import numpy as np

    np.save(path, sphere(6))
    expect(import_volume(filepath=str(path)) == {"FINISHED"}, "import after re-enable failed")
    s.data["classes"] = addon("cvr_addon.registration").CLASSES


@check("registered", groups=BOTH, rank=2)
def check_uninstall(s: Session) -> None:
    """Uninstall removes the files and every registration."""
    import addon_utils

    b = bpy()
    menu_func = addon("cvr_addon.import_operator").menu_func_import
    reset()
    repos = b.context.preferences.extensions.repos
    index = next(i for i, r in enumerate(repos) if r.module == REPO_MODULE)
    result = b.ops.extensions.package_uninstall(
        repo_directory=repos[index].directory, repo_index=index, pkg_id=PKG_ID
    )
    expect(result == {"FINISHED"}, f"package_uninstall returned {result}")
    expect(not any(addon_utils.check(MODULE)), f"{MODULE} still enabled")
    expect(not Path(s.data["ext_dir"]).exists(), "package files left after uninstall")
    for cls in s.data["classes"]:
        expect(not cls.is_registered, f"{cls.__name__} still registered")
    expect_nothing_registered("after uninstall")
    try:
        b.ops.cvr.import_volume(filepath="x.npy")
    except (AttributeError, KeyError, RuntimeError):
        pass
    else:
        raise AssertionError("bpy.ops.cvr.import_volume is still callable")
    funcs = b.types.TOPBAR_MT_file_import._dyn_ui_initialize()
    expect(menu_func not in funcs, "File > Import entry still present")


# ------------------------------------------------------------- render checks (group "render")
#
# A small synthetic volume with one bright blob at a known voxel, placed with a
# rotated, non-uniformly scaled object and an anisotropic spacing, is rendered
# through bpy.ops.cvr.render; Blender's own world_to_camera_view says where the
# blob and the box corners must land.

BLOB_SHAPE = (24, 28, 32)
BLOB_SPACING = (2.0, 1.0, 1.5)
BLOB_INDEX = (6, 20, 9)
RENDER_GROUP = ("render",)


def blob(shape=BLOB_SHAPE, centre=BLOB_INDEX, sigma: float = 1.3):
    """Zeros with one Gaussian blob (peak 1000) centred on voxel ``centre``, float32."""
    import numpy as np

    idx = np.indices(shape, dtype=np.float32)
    r2 = sum((idx[a] - centre[a]) ** 2 for a in range(3))
    return (1000.0 * np.exp(-r2 / (2 * sigma * sigma))).astype(np.float32)


def exr_channels(path: Path) -> tuple[dict, dict]:
    """Channels and header of an EXR file, via the packaged core.image.exr."""
    return core("image.exr").read_exr(path)


def exr_rgba(channels: dict, prefix: str = "ViewLayer.Combined."):
    import numpy as np

    names = [prefix + c for c in "RGBA"]
    if names[0] not in channels:
        names = list("RGBA")
    return np.stack([np.asarray(channels[n], np.float32) for n in names], axis=-1)


def image_rgba(name: str):
    """A Blender image's pixels, top row first, (H, W, 4)."""
    import numpy as np

    img = bpy().data.images[name]
    w, h = img.size
    px = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(px)
    return px.reshape(h, w, 4)[::-1]


def add_camera(kind: str, location, target, **settings):
    """A camera of ``kind`` ("ORTHO"/"PERSP") at ``location`` looking at ``target``."""
    from mathutils import Vector

    b = bpy()
    data = b.data.cameras.new("cam")
    data.type = kind
    for key, value in settings.items():
        setattr(data, key, value)
    cam = b.data.objects.new("cam", data)
    b.context.scene.collection.objects.link(cam)
    cam.location = location
    direction = Vector(target) - Vector(location)
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    b.context.scene.camera = cam
    return cam


def blob_scene(s: Session, kind: str):
    """Reset, import the blob volume and add a camera of ``kind``; returns (obj, cam)."""
    import numpy as np

    b = bpy()
    reset()
    path = s.scratch / "blob.npy"
    if not path.exists():
        np.save(path, blob())
    vol = core("volume").as_volume(np.load(path), spacing=BLOB_SPACING)
    cvr_path = s.scratch / "blob.cvr"
    if not cvr_path.exists():
        codec = core("codec")
        core("format.cvrfile").write(
            cvr_path, codec.encode(vol, codec.EncodeSettings(block=4, psnr=55.0))
        )
    expect(import_volume(filepath=str(cvr_path)) == {"FINISHED"}, "blob import failed")
    obj = b.data.objects["blob"]
    obj.location = (5.0, -3.0, 2.0)
    obj.rotation_euler = (0.4, -0.3, 0.8)
    obj.scale = (1.2, 0.7, 1.0)
    obj.cvr.transfer_function = "EXPONENTIAL"
    obj.cvr.k = 3.0
    r = b.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 240, 180, 50
    if kind == "ORTHO":
        cam = add_camera(
            "ORTHO",
            (40.0, -110.0, 45.0),
            (5.0, -3.0, 2.0),
            ortho_scale=80.0,
            shift_x=0.06,
            shift_y=-0.04,
            sensor_fit="VERTICAL",
        )
    else:
        cam = add_camera(
            "PERSP",
            (30.0, -75.0, 35.0),
            (5.0, -3.0, 2.0),
            lens=35.0,
            shift_x=-0.05,
            shift_y=0.03,
            sensor_fit="AUTO",
        )
    b.context.view_layer.update()
    return obj, cam


def to_pixels(scene, cam, world_points):
    """``(c, r, Z)`` per world point from Blender's own world_to_camera_view (row 0 top)."""
    import numpy as np
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    r = scene.render
    w = r.resolution_x * r.resolution_percentage // 100
    h = r.resolution_y * r.resolution_percentage // 100
    out = []
    for p in world_points:
        x, y, z = world_to_camera_view(scene, cam, Vector(p))
        out.append((x * w - 0.5, (1.0 - y) * h - 0.5, z))
    return np.array(out)


def box_corners_index(shape):
    import numpy as np

    n = np.asarray(shape, float)
    return np.array(
        [
            [a, b_, c]
            for a in (-0.5, n[0] - 0.5)
            for b_ in (-0.5, n[1] - 0.5)
            for c in (-0.5, n[2] - 0.5)
        ]
    )


def index_to_world(obj, shape, spacing, points):
    import numpy as np

    cm = addon("cvr_addon.camera_map")
    local = np.c_[points, np.ones(len(points))] @ cm.index_to_local(shape, spacing).T
    return local @ np.array(obj.matrix_world).T


def core_layer(cv, mapping, tf):
    """What the layer must be, straight from core.render: a balanced Fourier render of the
    camera's view at full size (fast and balanced are never resampled, whatever the
    magnification; see cvr_addon.layers).  Returns (rgba, [rendered width, height])."""
    ref = core("render.pipeline").render(cv, mapping.core_view(), tf, quality="balanced").rgba
    return ref, [mapping.width, mapping.height]


def bright_centroid(rgba):
    """Intensity-weighted centroid (c, r) of the pixels above half the peak, and the peak pixel."""
    import numpy as np

    v = rgba[..., 0]
    mask = v >= 0.5 * v.max()
    rr, cc = np.nonzero(mask)
    wgt = v[mask]
    peak = np.unravel_index(np.argmax(v), v.shape)
    return np.array([np.sum(cc * wgt) / wgt.sum(), np.sum(rr * wgt) / wgt.sum()]), peak


def check_camera_render(s: Session, kind: str) -> None:
    """Shared body of the orthographic and perspective render checks.

    The blob's position is checked on an X-ray image (a pure projection); its depth
    on an exponential (opaque) one, whose depth map the core computes.
    """
    import numpy as np

    b = bpy()
    obj, cam = blob_scene(s, kind)
    scene = b.context.scene
    cv = core("format.cvrfile").from_bytes(addon("cvr_addon.storage").payload_bytes(obj))
    mapping = addon("cvr_addon.scene_render").mapping_for(scene, cam, obj, cv.shape, cv.spacing)
    # camera_map against Blender's world_to_camera_view: the 8 corners of the box.
    corners = box_corners_index(cv.shape)
    want = to_pixels(scene, cam, index_to_world(obj, cv.shape, cv.spacing, corners)[:, :3])
    got = mapping.index_to_pixel(corners)
    err = np.abs(got - want).max(axis=0)
    expect(err[0] < 2e-3 and err[1] < 2e-3, f"box corners off by {err[:2]} px")
    expect(err[2] < 1e-4 * np.abs(want[:, 2]).max(), f"corner Z off by {err[2]}")
    centre_world = index_to_world(obj, cv.shape, cv.spacing, np.array([BLOB_INDEX], float))
    ((c0, r0, z0),) = to_pixels(scene, cam, centre_world[:, :3])
    transfer = core("render.transfer")
    for tf_kind, k in (("XRAY", 0.05), ("EXPONENTIAL", 3.0)):
        obj.cvr.transfer_function, obj.cvr.k = tf_kind, k
        out = s.scratch / f"layer_{kind.lower()}_{tf_kind.lower()}.exr"
        t0 = time.perf_counter()
        expect(b.ops.cvr.render(filepath=str(out), write_png=True) == {"FINISHED"}, "failed")
        s.data[f"render_{kind.lower()}_{tf_kind.lower()}_seconds"] = time.perf_counter() - t0
        expect(out.is_file() and out.with_suffix(".png").is_file(), "EXR or PNG not written")
        ch, attrs = exr_channels(out)
        expect(
            {"ViewLayer.Combined.R", "ViewLayer.Combined.A", "ViewLayer.Depth.Z"} <= set(ch),
            f"EXR channels {sorted(ch)}",
        )
        expect(attrs.get("cvr.camera") == kind, f"cvr.camera {attrs.get('cvr.camera')}")
        for key in ("cvr.pixel_to_index", "cvr.tf", "cvr.k", "cvr.method", "cvr.volumes"):
            expect(key in attrs, f"EXR lacks {key}")
        rgba = exr_rgba(ch)
        depth = np.asarray(ch["ViewLayer.Depth.Z"], np.float64)
        expect(rgba.shape == (90, 120, 4), f"layer is {rgba.shape}, expected 120x90 (50 %)")
        # The image datablock holds the same pixels (Blender's bottom-up rows flipped).
        expect(np.array_equal(image_rgba("CVR Render"), rgba), "CVR Render image != EXR")
        # The matrix is camera_map's, from the same camera and object.
        m = np.asarray(attrs["cvr.pixel_to_index"], np.float64)
        expect(np.allclose(m, mapping.pixel_to_index, rtol=0, atol=1e-9), "pixel_to_index")
        # Same pixels as the core's own renderer (see core_layer).
        tf = transfer.TransferFunction(tf_kind.lower(), k)
        ref, size = core_layer(cv, mapping, tf)
        expect(json.loads(attrs["cvr.render_size"]) == size, f"render size {size}")
        mse = float(np.mean((ref - rgba) ** 2))
        expect(mse < 1e-8, f"{tf_kind}: EXR differs from core.render (MSE {mse:.3g})")
        if kind == "ORTHO":  # and close to the ground truth, ray casting at full size
            truth = core("render.pipeline").render_raycast(cv, mapping.core_view(), tf).rgba
            err = float(np.sqrt(np.mean((truth - rgba) ** 2)) / max(truth.max(), 1e-9))
            s.data[f"ortho_{tf_kind.lower()}_rel_rms_vs_raycast"] = err
            expect(err < 0.05, f"{tf_kind}: relative RMS {err:.3f} against ray casting")
        centroid, peak = bright_centroid(rgba)
        empty = rgba[..., 3] == 0
        expect(empty.any() and np.all(depth[empty] == 1e10), "empty pixels must have Z = 1e10")
        if tf_kind == "XRAY":
            # The blob lands where Blender projects its centre voxel.
            off = float(np.hypot(centroid[0] - c0, centroid[1] - r0))
            s.data[f"blob_offset_{kind.lower()}_px"] = off
            expect(off < 0.5, f"blob at {centroid}, Blender projects it to {(c0, r0)} ({off:.2f})")
        else:
            # Blender Z of the blob's centre, within the blob's extent (front-weighted).
            extent = 3 * 1.3 * max(BLOB_SPACING) * 1.2
            zp = float(depth[peak])
            # (The core's depth is a per-subcube mid-point, so only the blob's extent.)
            expect(abs(zp - z0) < extent, f"depth at the blob {zp:.3f}, Blender Z {z0:.3f}")


@check("registered", groups=RENDER_GROUP)
def check_render_ortho(s: Session) -> None:
    """Orthographic camera: matrix, pixels, blob position and depth match Blender and core."""
    check_camera_render(s, "ORTHO")


@check("registered", groups=RENDER_GROUP)
def check_render_perspective(s: Session) -> None:
    """Perspective camera: corners, blob position and depth match world_to_camera_view."""
    import inspect

    params = inspect.signature(core("render.pipeline").render).parameters
    if "PerspectiveView" not in str(params["view"].annotation):
        raise Skip("core.render does not accept a PerspectiveView yet")
    check_camera_render(s, "PERSP")


@check("render_ortho", groups=RENDER_GROUP)
def check_render_colour_ramp(s: Session) -> None:
    """The Colour Ramp transfer function: the ramp is sampled into the core's table."""
    import numpy as np

    b = bpy()
    obj, _cam = blob_scene(s, "ORTHO")
    obj.cvr.transfer_function = "TABLE"
    ramp = obj.cvr.ramp.color_ramp
    for e in ramp.elements:
        e.color = (e.position, 0.2 * e.position, 0.0, min(1.0, 0.9 * e.position))
    obj.cvr.k = 2.0
    out = s.scratch / "layer_ramp.exr"
    expect(b.ops.cvr.render(filepath=str(out)) == {"FINISHED"}, "render failed")
    ch, attrs = exr_channels(out)
    rgba = exr_rgba(ch)
    expect(attrs["cvr.tf"] == "table", f"cvr.tf {attrs['cvr.tf']}")
    seen = rgba[..., 3] > 0.2
    expect(seen.any(), "the ramp render shows nothing")
    expect(np.all(rgba[seen, 0] > rgba[seen, 1]) and np.all(rgba[seen, 2] < 1e-3), "not red")
    opacity, colour = addon("cvr_addon.transfer_ramp").sample_ramp(ramp)
    tf = core("render.transfer").TransferFunction(
        "table", 2.0, opacity_table=opacity, color_table=colour
    )
    cv = core("format.cvrfile").from_bytes(addon("cvr_addon.storage").payload_bytes(obj))
    mapping = addon("cvr_addon.scene_render").mapping_for(
        b.context.scene, b.context.scene.camera, obj, cv.shape, cv.spacing
    )
    ref, _size = core_layer(cv, mapping, tf)
    expect(float(np.mean((ref - rgba) ** 2)) < 1e-8, "ramp render differs from core.render")


def layer_state() -> dict:
    """scene_state() plus the CVR images' pixels, for 'nothing changed' checks."""
    state = scene_state()
    b = bpy()
    for name in ("CVR Render", "CVR Depth"):
        if name in b.data.images:
            state[name] = sha(image_rgba(name).tobytes())
    return state


@check("render_ortho", groups=RENDER_GROUP)
def check_render_failures(s: Session) -> None:
    """No camera, a missing sidecar, no volume: RuntimeError, scene and files unchanged."""
    import numpy as np

    b = bpy()
    obj, cam = blob_scene(s, "ORTHO")
    out = s.scratch / "fail.exr"
    expect(b.ops.cvr.render(filepath=str(out)) == {"FINISHED"}, "first render failed")
    exr_sha = sha(out.read_bytes())

    def expect_failure(label: str, needle: str, **kw) -> None:
        before = layer_state()
        try:
            b.ops.cvr.render(filepath=str(out), **kw)
        except RuntimeError as e:
            expect("Cannot render the volume layer" in str(e), f"{label}: message {e}")
            expect(needle in str(e), f"{label}: message does not say {needle!r}: {e}")
        else:
            raise AssertionError(f"{label}: the render did not fail")
        expect(layer_state() == before, f"{label}: the scene changed")
        expect(sha(out.read_bytes()) == exr_sha, f"{label}: the EXR file changed")

    scene = b.context.scene
    scene.camera = None
    expect_failure("no camera", "no camera")
    scene.camera = cam
    cam.data.type = "PANO"
    expect_failure("panoramic camera", "panoramic")
    cam.data.type = "ORTHO"
    plain = b.data.objects.new("plain", b.data.meshes.new("plain"))
    scene.collection.objects.link(plain)
    b.context.view_layer.objects.active = plain
    expect_failure("active object not a volume", "not a compressed volume", scope="ACTIVE")
    obj.hide_set(True)
    expect_failure("no visible volume", "no compressed volume")
    obj.hide_set(False)
    # Sidecar storage whose file has gone.
    folder = s.scratch / "render_sidecar"
    folder.mkdir(exist_ok=True)
    b.ops.wm.save_as_mainfile(filepath=str(folder / "scene.blend"))
    np.save(folder / "side.npy", blob((8, 8, 8), (4, 4, 4)))
    expect(
        import_volume(filepath=str(folder / "side.npy"), storage="SIDECAR") == {"FINISHED"},
        "sidecar import failed",
    )
    (folder / "side.cvr").unlink()
    expect_failure("missing sidecar", "side.cvr")
    # A cancelled render raises CvrCancelled before anything is written.
    b.data.objects.remove(b.data.objects["side"], do_unlink=True)
    before = layer_state()
    prepared = addon("cvr_addon.scene_render").prepare(scene, b.context.view_layer, "VISIBLE")
    try:
        addon("cvr_addon.layers").render_all(prepared.jobs, cancel=lambda: True)
    except core("errors").CvrCancelled:
        pass
    else:
        raise AssertionError("cancel() was ignored")
    expect(layer_state() == before, "a cancelled render changed the scene")


def cycles_scene(s: Session, kind: str = "PERSP"):
    """A floor, a cube, a light and the ball volume, rendered by Cycles at 64x48."""
    b = bpy()
    reset()
    import numpy as np

    path = s.scratch / "ball.npy"
    np.save(path, sphere(20))
    expect(import_volume(filepath=str(path), block=4) == {"FINISHED"}, "ball import failed")
    obj = b.data.objects["ball"]
    obj.scale = (1.5, 1.5, 1.5)
    obj.cvr.transfer_function = "EXPONENTIAL"
    obj.cvr.k = 6.0
    scene = b.context.scene
    floor = b.data.meshes.new("floor")
    floor.from_pydata(
        [(-60, -60, -18), (60, -60, -18), (60, 60, -18), (-60, 60, -18)], [], [(0, 1, 2, 3)]
    )
    scene.collection.objects.link(b.data.objects.new("floor", floor))
    cube = b.data.meshes.new("cube")
    h = 5.0
    cube.from_pydata(
        [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)],
        [],
        [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)],
    )
    cube_obj = b.data.objects.new("cube", cube)
    cube_obj.location = (14.0, -30.0, 0.0)  # between the camera and the ball's right half
    scene.collection.objects.link(cube_obj)
    sun = b.data.objects.new("sun", b.data.lights.new("sun", "SUN"))
    sun.rotation_euler = (0.6, 0.2, 0.4)
    scene.collection.objects.link(sun)
    add_camera(kind, (0.0, -90.0, 10.0), (0.0, 0.0, 0.0), lens=40.0, ortho_scale=60.0)
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 64, 48, 100
    r.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 2
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.seed = 0
    set_image_format(r.image_settings, "OPEN_EXR")
    r.image_settings.color_depth = "32"
    scene.cvr.output_path = str(s.scratch / "comp_layer_####.exr")
    return obj


def scene_depth(path: Path):
    """The scene's Z pass, rendered through a throw-away compositor tree.

    (Blender 5.0 writes only the Combined pass into a multilayer EXR of the render.)
    """
    import numpy as np

    b = bpy()
    scene = b.context.scene
    b.context.view_layer.use_pass_z = True
    if hasattr(scene, "compositing_node_group"):  # Blender 5.x: a node group
        tree = b.data.node_groups.new("depth only", "CompositorNodeTree")
        tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        rl, out = tree.nodes.new("CompositorNodeRLayers"), tree.nodes.new("NodeGroupOutput")
        tree.links.new(rl.outputs["Depth"], out.inputs[0])
        scene.compositing_node_group = tree
        render_still(path, compositing=True)
        scene.compositing_node_group = None
        b.data.node_groups.remove(tree)
    else:  # Blender 4.x: the scene's own tree with a Composite node
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        rl, out = tree.nodes.new("CompositorNodeRLayers"), tree.nodes.new("CompositorNodeComposite")
        tree.links.new(rl.outputs["Depth"], out.inputs["Image"])
        render_still(path, compositing=True)
        tree.nodes.clear()
        scene.use_nodes = False
    return np.asarray(exr_channels(path)[0]["R"], np.float64)


def render_still(path: Path, compositing: bool, multilayer: bool = False) -> None:
    b = bpy()
    r = b.context.scene.render
    r.use_compositing = compositing
    set_image_format(r.image_settings, "OPEN_EXR", multilayer)
    r.image_settings.color_depth = "32"
    r.image_settings.exr_codec = "ZIP"  # what core.image.exr_numpy reads back
    r.filepath = str(path)
    r.use_file_extension = False
    b.ops.render.render(write_still=True)
    expect(path.is_file(), f"render did not write {path}")


@check("registered", groups=RENDER_GROUP)
def check_compositing(s: Session) -> None:
    """Alpha Over and Z Combine of the CVR layer with a Cycles render; idempotent setup."""
    import numpy as np

    b = bpy()
    obj = cycles_scene(s)
    scene = b.context.scene
    t0 = time.perf_counter()
    render_still(s.scratch / "scene_only.exr", compositing=False)
    s.data["cycles_64x48_seconds"] = time.perf_counter() - t0
    scene_rgba = exr_rgba(exr_channels(s.scratch / "scene_only.exr")[0])
    scene_z = scene_depth(s.scratch / "scene_depth.exr")
    s.data["scene_rgba"] = scene_rgba
    # The user's own compositor tree, with a node of theirs that must survive.
    node_group_api = hasattr(scene, "compositing_node_group")  # Blender 5.x; 4.x: node_tree
    if node_group_api:
        tree = b.data.node_groups.new("My Compositing", "CompositorNodeTree")
        scene.compositing_node_group = tree
        tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        tree.nodes.new("NodeGroupOutput").name = "My Output"
    else:
        scene.use_nodes = True
        tree = scene.node_tree
        tree.nodes.clear()
        tree.nodes.new("CompositorNodeComposite").name = "My Output"
    tree.nodes.new("CompositorNodeBlur").name = "My Blur"
    expect(obj.cvr.render_with_scene is False, "render_with_scene must start off")
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    names = sorted(n.name for n in tree.nodes)
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    expect(sorted(n.name for n in tree.nodes) == names, f"not idempotent: {names}")
    expect({"My Blur", "My Output"} <= set(names), f"user nodes removed: {names}")
    current = scene.compositing_node_group if node_group_api else scene.node_tree
    expect(current == tree, "the user's tree was replaced")
    expect(obj.cvr.render_with_scene, "render_with_scene was not turned on")
    mix = [n for n in tree.nodes if n.bl_idname == "CompositorNodeAlphaOver"]
    expect(len(mix) == 1 and mix[0].outputs[0].links[0].to_node.name == "My Output", "wiring")
    render_still(s.scratch / "alpha_over.exr", compositing=True)
    ch, _ = exr_channels(s.scratch / "alpha_over.exr")
    comp = exr_rgba(ch)
    layer_path = s.scratch / f"comp_layer_{scene.frame_current:04d}.exr"
    expect(layer_path.is_file(), f"the render_pre handler did not write {layer_path}")
    layer = exr_rgba(exr_channels(layer_path)[0])
    expect(np.array_equal(image_rgba("CVR Render"), layer), "CVR Render image != layer file")
    expected = layer + (1.0 - layer[..., 3:4]) * scene_rgba
    err = np.abs(comp[..., :3] - expected[..., :3]).max()
    expect(err < 1e-3, f"Alpha Over result differs from layer over scene by {err}")
    vol = layer[..., 3] > 0.9
    geo = (layer[..., 3] == 0) & (scene_rgba[..., 3] > 0.99)
    expect(vol.sum() > 50 and geo.sum() > 50, f"{vol.sum()} volume and {geo.sum()} geometry px")
    expect(np.allclose(comp[geo, :3], scene_rgba[geo, :3], atol=1e-4), "geometry pixels changed")
    # Z Combine: the cube in front of the ball hides it, elsewhere the ball hides the floor.
    expect(b.ops.cvr.setup_compositing(mode="Z_COMBINE") == {"FINISHED"}, "Z setup failed")
    expect(
        not [n for n in tree.nodes if n.bl_idname == "CompositorNodeAlphaOver"],
        "Alpha Over node left behind",
    )
    render_still(s.scratch / "z_combine.exr", compositing=True)
    comp = exr_rgba(exr_channels(s.scratch / "z_combine.exr")[0])
    layer_z = np.asarray(exr_channels(layer_path)[0]["ViewLayer.Depth.Z"], np.float64)
    front_geo = (scene_rgba[..., 3] > 0.99) & (scene_z < layer_z - 1.0) & (layer[..., 3] > 0.9)
    front_vol = (layer[..., 3] > 0.99) & (layer_z < scene_z - 1.0)
    from_pad = np.pad(front_geo, 1)
    inner_geo = (
        front_geo
        & from_pad[:-2, 1:-1]
        & from_pad[2:, 1:-1]
        & from_pad[1:-1, :-2]
        & from_pad[1:-1, 2:]
    )
    expect(inner_geo.sum() > 10 and front_vol.sum() > 50, f"{inner_geo.sum()} / {front_vol.sum()}")
    expect(
        np.allclose(comp[inner_geo, :3], scene_rgba[inner_geo, :3], atol=2e-3), "cube not in front"
    )
    expect(np.allclose(comp[front_vol, :3], layer[front_vol, :3], atol=2e-2), "ball not in front")
    # The layer's faint rim in front of the scene is laid over it, not darkened: Z Combine's
    # anti-aliasing (off) blended the inputs there without their alpha (a dark outline).
    zc = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeZcombine")
    aa = zc.inputs["Anti-Alias"].default_value if "Anti-Alias" in zc.inputs else zc.use_antialias_z
    expect(not aa, "Z Combine anti-aliasing is on")
    over = layer + (1.0 - layer[..., 3:4]) * scene_rgba
    rim = (layer[..., 3] > 1e-4) & (layer[..., 3] < 0.05) & (layer_z < scene_z)
    rim &= scene_rgba[..., 3] > 0.99
    expect(rim.sum() > 20, f"only {rim.sum()} faint rim pixels in front of the scene")
    err = float(np.abs(comp[rim, :3] - over[rim, :3]).max())
    expect(err < 2e-2, f"the layer's rim differs from layer over scene by {err}")
    # The layer's OpenEXR file as the source: Combined and Depth passes of the file.
    expect(
        b.ops.cvr.setup_compositing(mode="Z_COMBINE", source="FILE") == {"FINISHED"},
        "setup with the file source failed",
    )
    node = next(n for n in tree.nodes if n.name == "CVR Volume Layer")
    expect(node.image.source == "FILE" and node.image.type == "MULTILAYER", "not the EXR")
    expect(Path(b.path.abspath(node.image.filepath)) == layer_path, f"{node.image.filepath}")
    zc = next(n for n in tree.nodes if n.bl_idname == "CompositorNodeZcombine")
    expect(zc.inputs[3].links[0].from_socket.name == "Depth", "Depth pass not used")
    render_still(s.scratch / "z_combine_file.exr", compositing=True)
    from_file = exr_rgba(exr_channels(s.scratch / "z_combine_file.exr")[0])
    err = float(np.abs(from_file - comp).max())
    expect(err < 1e-3, f"file-source Z Combine differs from the image source by {err}")
    expect(b.ops.cvr.setup_compositing(mode="Z_COMBINE") == {"FINISHED"}, "back to images")
    s.data["compositing_nodes"] = sorted(n.name for n in tree.nodes)


@check("compositing", groups=RENDER_GROUP)
def check_render_animation(s: Session) -> None:
    """render(animation=True) re-renders the CVR layer for every frame before compositing."""
    import numpy as np

    b = bpy()
    scene = b.context.scene
    obj = b.data.objects["ball"]
    scene.frame_start, scene.frame_end = 1, 2
    scene.frame_set(1)
    obj.location = (-8.0, 0.0, 0.0)
    obj.keyframe_insert("location", frame=1)
    obj.location = (8.0, 0.0, 0.0)
    obj.keyframe_insert("location", frame=2)
    scene.frame_set(1)  # the current frame shows its keyed value, as it would in the UI
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    r = scene.render
    r.use_compositing = True
    set_image_format(r.image_settings, "OPEN_EXR")
    r.filepath = str(s.scratch / "anim_####.exr")
    r.use_file_extension = False
    for f in (1, 2):
        (s.scratch / f"comp_layer_{f:04d}.exr").unlink(missing_ok=True)
    b.ops.render.render(animation=True)
    centroids = []
    for f in (1, 2):
        layer_path = s.scratch / f"comp_layer_{f:04d}.exr"
        expect(layer_path.is_file(), f"no layer for frame {f}")
        ch, attrs = exr_channels(layer_path)
        expect(int(attrs["cvr.frame"]) == f, f"layer of frame {f} says {attrs['cvr.frame']}")
        layer = exr_rgba(ch)
        comp = exr_rgba(exr_channels(s.scratch / f"anim_{f:04d}.exr")[0])
        vol = layer[..., 3] > 0.9
        expect(vol.sum() > 30, f"frame {f}: no volume in the layer")
        # Alpha Over of this frame's layer over the (static) scene.
        expected = layer + (1.0 - layer[..., 3:4]) * s.data["scene_rgba"]
        diff = np.abs(comp[..., :3] - expected[..., :3]).max()
        expect(diff < 1e-3, f"frame {f}: not this frame's layer over the scene ({diff:.4f})")
        cc = np.nonzero(vol)[1]
        centroids.append(cc.mean())
    expect(centroids[1] - centroids[0] > 3, f"the volume did not move between frames {centroids}")


@check("render_ortho", groups=RENDER_GROUP)
def check_render_save_reload(s: Session) -> None:
    """Save, reopen: settings, ramp and compositing survive, and the render is identical."""
    import numpy as np

    b = bpy()
    obj, _cam = blob_scene(s, "ORTHO")
    obj.cvr.transfer_function = "TABLE"
    ramp = obj.cvr.ramp.color_ramp
    ramp.elements[1].color = (0.2, 0.9, 0.3, 0.05)
    obj.cvr.k = 1.5
    obj.cvr.quality = "HIGH"
    b.context.scene.cvr.write_png = True
    out1 = s.scratch / "before_reload.exr"
    expect(b.ops.cvr.render(filepath=str(out1)) == {"FINISHED"}, "render failed")
    settings = snapshot_settings(obj)
    elements = [(e.position, tuple(e.color)) for e in ramp.elements]
    blend = s.scratch / "render_reload.blend"
    b.ops.wm.save_as_mainfile(filepath=str(blend))
    reset()
    b.ops.wm.open_mainfile(filepath=str(blend))
    obj = b.data.objects["blob"]
    now = snapshot_settings(obj)
    diff = {k: (settings[k], now[k]) for k in settings if settings[k] != now[k]}
    expect(not diff, f"settings changed on reload: {diff}")
    expect(obj.cvr.ramp is not None, "the colour ramp was lost")
    got = [(e.position, tuple(e.color)) for e in obj.cvr.ramp.color_ramp.elements]
    expect(got == elements, f"ramp changed: {got} != {elements}")
    expect(b.context.scene.cvr.write_png, "scene settings lost")
    expect(len(_our_handlers()) == len(HANDLER_LISTS), "handlers lost on file load")
    out2 = s.scratch / "after_reload.exr"
    expect(b.ops.cvr.render(filepath=str(out2)) == {"FINISHED"}, "render after reload failed")
    a = exr_rgba(exr_channels(out1)[0])
    c = exr_rgba(exr_channels(out2)[0])
    expect(np.array_equal(a, c), f"render after reload differs (max {np.abs(a - c).max()})")


def vdb_grid(vdb, vol, name: str, grid_shape):
    """Grid ``name`` of a Volume's ``.vdb`` file as an array in OpenVDB (x, y, z) order."""
    import numpy as np

    g = vdb.read(bpy().path.abspath(vol.filepath), name)
    arr = np.zeros(tuple(grid_shape)[::-1] + ((3,) if name == "emission" else ()), np.float32)
    g.copyToArray(arr)
    return arr


@check("render_ortho", groups=RENDER_GROUP)
def check_preview(s: Session) -> None:
    """Viewport preview from the DC coefficients: a VDB volume (or points), child, unrendered."""
    import numpy as np

    b = bpy()
    obj, _cam = blob_scene(s, "ORTHO")
    cv = core("format.cvrfile").from_bytes(addon("cvr_addon.storage").payload_bytes(obj))
    out1 = s.scratch / "no_preview.exr"
    expect(b.ops.cvr.render(filepath=str(out1)) == {"FINISHED"}, "render failed")
    b.context.view_layer.objects.active = obj
    preview = addon("cvr_addon.preview")
    if preview.openvdb_module() is None:
        raise Skip("Blender's openvdb module cannot be imported here")
    t0 = time.perf_counter()
    expect(b.ops.cvr.build_preview() == {"FINISHED"}, "build_preview failed")
    s.data["preview_seconds"] = time.perf_counter() - t0
    kids = preview.previews_of(obj)
    expect(len(kids) == 1 and kids[0].type == "VOLUME", f"previews {kids}")
    child = kids[0]
    expect(child.parent == obj and child.hide_render and child.cvr.is_preview, "preview flags")
    expect(not child.cvr.is_cvr, "the preview must not be a CVR volume")
    vol = child.data
    vol.grids.load()
    names = [g.name for g in vol.grids]
    expect(sorted(names) == ["absorption", "density", "emission"], f"grids {names}")
    active = vol.grids[vol.grids.active_index]
    expect(active.name == "density", "Solid shading would not draw the density")
    expect(vol.materials[0].name == preview.MATERIAL_NAME, "the preview has no material")
    # Blender places the grid with preview_transform: cells of box means, filling the box.
    pg = addon("cvr_addon.preview_grid")
    m = np.array(active.matrix_object)
    dc = pg.mean_grid(cv)
    cell = pg.cell_voxels(cv.settings.block, dc.shape, cv.shape)
    expect(cell < cv.settings.block, f"{cell}-voxel cells: no finer than one per subcube")
    expect(np.allclose(m, pg.preview_transform(cv.shape, cv.spacing, cell)), f"{m}")
    vdb = preview.openvdb_module()
    tf = addon("cvr_addon.transfer_ramp").transfer_function(obj)
    want = pg.proxy_grids(dc, tf, float(np.mean(cv.spacing)))["density"]
    arr = vdb_grid(vdb, vol, "density", dc.shape)
    expect(np.allclose(arr, want.transpose(2, 1, 0)), "the VDB grid is not the proxy density")
    # cell corners (-0.5 .. g - 0.5) map onto the box corners (g n >= shape: within a block)
    box = np.array([list(v) for v in obj.bound_box])
    lo = m @ [-0.5, -0.5, -0.5, 1.0]
    hi = m @ [*(np.array(dc.shape)[::-1] - 0.5), 1.0]
    block = cv.settings.block * np.array(cv.spacing)[::-1]
    expect(np.allclose(lo[:3], box.min(0), atol=1e-4), f"grid starts at {lo[:3]}, box {box.min(0)}")
    expect(np.all((hi[:3] >= box.max(0) - 1e-4) & (hi[:3] < box.max(0) + block)), f"{hi[:3]}")
    out2 = s.scratch / "with_preview.exr"
    expect(b.ops.cvr.render(filepath=str(out2)) == {"FINISHED"}, "render with preview failed")
    expect(
        np.array_equal(exr_rgba(exr_channels(out1)[0]), exr_rgba(exr_channels(out2)[0])),
        "the preview changed the CVR render",
    )
    # Fallback without OpenVDB: a point cloud from Geometry Nodes, replacing the volume.
    expect(b.ops.cvr.build_preview(use_openvdb=False) == {"FINISHED"}, "fallback failed")
    kids = preview.previews_of(obj)
    expect(len(kids) == 1 and kids[0].type == "MESH", f"previews after rebuild {kids}")
    dg = b.context.evaluated_depsgraph_get()
    ev = kids[0].evaluated_get(dg)
    points = [g for g in dg.object_instances if g.object.original == kids[0]]
    shown = pg.proxy_grids(dc, tf, float(np.mean(cv.spacing)))["density"]
    n_cells = int(np.count_nonzero(shown / shown.max() > preview.POINT_THRESHOLD))
    expect(len(kids[0].data.vertices) == n_cells and n_cells > 0, "one point per occupied cell")
    expect(ev is not None and points, "the point cloud preview is not evaluated")
    expect(kids[0].hide_render and not kids[0].cvr.is_cvr, "fallback preview flags")


@check("render_ortho", groups=RENDER_GROUP)
def check_preview_points(s: Session) -> None:
    """The point-cloud preview (Blender without openvdb) shows the transfer function's
    display value and is rebuilt when the transfer function or k changes."""
    import numpy as np

    b = bpy()
    obj, _cam = blob_scene(s, "ORTHO")
    b.context.view_layer.objects.active = obj
    preview, pg = addon("cvr_addon.preview"), addon("cvr_addon.preview_grid")
    tfs = addon("cvr_addon.transfer_ramp")
    cv = addon("cvr_addon.storage").load_compressed(obj)
    dc, voxel = pg.mean_grid(cv), float(np.mean(cv.spacing))
    expect(b.ops.cvr.build_preview(use_openvdb=False) == {"FINISHED"}, "point preview failed")
    for kind, k in (("XRAY", 1.0), ("LINEAR", 40.0), ("EXPONENTIAL", 0.2)):
        obj.cvr.transfer_function, obj.cvr.k = kind, k
        kids = preview.previews_of(obj)
        expect(len(kids) == 1 and kids[0].type == "MESH", f"{kind}: previews {kids}")
        shown = pg.proxy_grids(dc, tfs.transfer_function(obj), voxel)["density"]
        shown = shown / shown.max()
        keep = shown > preview.POINT_THRESHOLD
        values = np.zeros(len(kids[0].data.vertices), np.float32)
        kids[0].data.attributes["density"].data.foreach_get("value", values)
        expect(len(values) == int(keep.sum()), f"{kind} k={k}: {len(values)} points")
        expect(np.allclose(np.sort(values), np.sort(shown[keep])), f"{kind} k={k}: densities")
    obj.cvr.transfer_function, obj.cvr.k = "TABLE", 1.0
    for stop, rgb in ((None, None), (2, (0.0, 1.0, 0.0)), (3, (0.0, 0.0, 1.0))):
        if stop is not None:  # edited inside the ramp, followed on the next depsgraph update
            obj.cvr.ramp.color_ramp.elements[stop].color = rgb + (0.4,)
            b.context.view_layer.update()
        child = preview.previews_of(obj)[0]
        shown = pg.proxy_grids(dc, tfs.transfer_function(obj), voxel)["density"]
        keep = shown / shown.max() > preview.POINT_THRESHOLD
        want = pg.point_colours(dc, tfs.transfer_function(obj))[keep]
        got = np.zeros((len(child.data.vertices), 4), np.float32)
        child.data.attributes[preview.COLOR_ATTRIBUTE].data.foreach_get("color", got.ravel())
        order = lambda c: np.lexsort(c[:, :3].T)  # noqa: E731
        expect(np.allclose(got[order(got), :3], want[order(want)], atol=1e-5), f"stop {stop}")
        dg = b.context.evaluated_depsgraph_get()
        clouds = [g.object for g in dg.object_instances if g.object.original == child]
        mats = [m.name for o in clouds if o.data for m in getattr(o.data, "materials", []) if m]
        expect(preview.POINTS_MATERIAL in mats, f"the points' material: {mats}")


# ------------------------------------------------- the layer follows the scene (group "render")
#
# Each check compares the F12 frame (bpy.ops.render.render with the compositor on) with
# the scene's own render (compositor off, or the CVR nodes fed an empty layer): a volume
# deleted, hidden or excluded must not show, one shown again or added must.


def frame(path: Path):
    """F12 with the compositor: the frame's RGBA (H, W, 4)."""
    render_still(path, compositing=True)
    return exr_rgba(exr_channels(path)[0])


def plain_frame(path: Path):
    """The scene's own render (compositor off): RGBA (H, W, 4)."""
    render_still(path, compositing=False)
    return exr_rgba(exr_channels(path)[0])


def expect_frame(got, want, label: str, tol: float = 1e-3) -> None:
    err = float(abs(got[..., :3] - want[..., :3]).max())
    expect(err < tol, f"{label}: the frame differs from the expected one by {err:.4f}")


def expect_volume_shown(got, plain, label: str) -> None:
    err = float(abs(got[..., :3] - plain[..., :3]).max())
    expect(err > 0.05, f"{label}: the frame shows no volume (max difference {err:.4f})")


@check("registered", groups=RENDER_GROUP)
def check_layer_follows_visibility(s: Session) -> None:
    """Camera icon, a collection disabled for renders, a collection excluded from the view
    layer, deleting and adding a volume: each changes the very next F12 frame."""
    b = bpy()
    obj = cycles_scene(s)
    scene = b.context.scene
    plain = plain_frame(s.scratch / "follow_plain.exr")
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    expect(scene.cvr.layer_with_scene, "Setup Compositing did not make the layer follow")
    shown = frame(s.scratch / "follow_shown.exr")
    expect_volume_shown(shown, plain, "visible volume")
    coll = b.data.collections.new("volumes")
    scene.collection.children.link(coll)
    coll.objects.link(obj)
    scene.collection.objects.unlink(obj)
    lc = b.context.view_layer.layer_collection.children["volumes"]
    toggles = (
        ("camera icon", lambda on: setattr(obj, "hide_render", not on)),
        ("collection disabled for renders", lambda on: setattr(coll, "hide_render", not on)),
        ("collection excluded from the view layer", lambda on: setattr(lc, "exclude", not on)),
    )
    for i, (label, toggle) in enumerate(toggles):
        toggle(False)
        expect_frame(frame(s.scratch / f"follow_off_{i}.exr"), plain, f"{label} off")
        toggle(True)
        expect_frame(frame(s.scratch / f"follow_on_{i}.exr"), shown, f"{label} on again")
    expect(b.ops.cvr.setup_compositing(mode="Z_COMBINE") == {"FINISHED"}, "Z setup failed")
    obj.hide_render = True
    expect_frame(frame(s.scratch / "follow_z_hidden.exr"), plain, "Z Combine, hidden")
    obj.hide_render = False
    b.data.objects.remove(obj, do_unlink=True)
    expect_frame(frame(s.scratch / "follow_deleted.exr"), plain, "volume deleted")
    # A volume imported now renders with the scene at once.
    b.context.view_layer.active_layer_collection = b.context.view_layer.layer_collection
    path = s.scratch / "ball.npy"
    expect(import_volume(filepath=str(path), block=4) == {"FINISHED"}, "second import failed")
    added = b.data.objects["ball"]
    expect(added.cvr.render_with_scene, "a volume added later does not render with the scene")
    added.scale = (1.5, 1.5, 1.5)
    added.cvr.transfer_function, added.cvr.k = "EXPONENTIAL", 6.0
    expect_volume_shown(frame(s.scratch / "follow_added.exr"), plain, "volume added")


@check("registered", groups=RENDER_GROUP)
def check_layer_reopened_hidden(s: Session) -> None:
    """A .blend saved with every volume hidden renders as the scene alone when reopened,
    with the add-on running and without its handlers (as if it were not installed)."""
    import numpy as np

    b = bpy()
    obj = cycles_scene(s)
    plain = plain_frame(s.scratch / "reopen_plain.exr")
    expect(b.ops.cvr.setup_compositing(mode="Z_COMBINE") == {"FINISHED"}, "setup failed")
    expect_volume_shown(frame(s.scratch / "reopen_shown.exr"), plain, "before saving")
    obj.hide_render = True
    blend = s.scratch / "reopen_hidden.blend"
    b.ops.wm.save_as_mainfile(filepath=str(blend))
    reset()
    b.ops.wm.open_mainfile(filepath=str(blend))
    # Blender regenerates the layer images from their generated colour: empty, not black.
    expect(float(np.abs(image_rgba("CVR Render")).max()) == 0.0, "CVR Render reopened not empty")
    ours = _our_handlers()
    for name, f in ours:
        getattr(b.app.handlers, name).remove(f)
    try:
        expect_frame(frame(s.scratch / "reopen_no_addon.exr"), plain, "reopened, no handlers")
    finally:
        for name, f in ours:
            getattr(b.app.handlers, name).append(f)
    got = frame(s.scratch / "reopen_hidden.exr")
    expect_frame(got, plain, "reopened with the volume hidden")
    expect(float(got[..., 3].min()) > 0.99, "the reopened frame is not the opaque scene")


@check("registered", groups=RENDER_GROUP)
def check_layer_animated_visibility(s: Session) -> None:
    """An animation whose volume is hidden on frame 2 only: frame 2 is the scene alone."""
    b = bpy()
    obj = cycles_scene(s)
    scene = b.context.scene
    plain = plain_frame(s.scratch / "anim_vis_plain.exr")
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    for f, hidden in ((1, False), (2, True), (3, False)):
        obj.hide_render = hidden
        obj.keyframe_insert("hide_render", frame=f)
    scene.frame_start, scene.frame_end = 1, 3
    scene.frame_set(1)
    r = scene.render
    r.use_compositing = True
    set_image_format(r.image_settings, "OPEN_EXR")
    r.image_settings.exr_codec = "ZIP"
    r.filepath = str(s.scratch / "anim_vis_####.exr")
    r.use_file_extension = False
    b.ops.render.render(animation=True)
    for f in (1, 2, 3):
        got = exr_rgba(exr_channels(s.scratch / f"anim_vis_{f:04d}.exr")[0])
        if f == 2:
            expect_frame(got, plain, "frame 2 (volume hidden)")
        else:
            expect_volume_shown(got, plain, f"frame {f}")


@check("registered", groups=RENDER_GROUP)
def check_layer_missing_sidecar(s: Session) -> None:
    """F12 with a sidecar gone: the frame renders with the other volumes, and the warning
    is in the layer file, the frame's metadata, the panel and the console."""
    import numpy as np

    b = bpy()
    cycles_scene(s)
    scene = b.context.scene
    folder = s.scratch / "f12_sidecar"
    folder.mkdir(exist_ok=True)
    b.ops.wm.save_as_mainfile(filepath=str(folder / "scene.blend"))
    np.save(folder / "side.npy", blob((8, 8, 8), (4, 4, 4)))
    expect(
        import_volume(filepath=str(folder / "side.npy"), storage="SIDECAR") == {"FINISHED"},
        "sidecar import failed",
    )
    side = b.data.objects["side"]
    side.location, side.scale = (-20.0, 0.0, 0.0), (2.0, 2.0, 2.0)
    expect(b.ops.cvr.setup_compositing(mode="ALPHA_OVER") == {"FINISHED"}, "setup failed")
    plain = plain_frame(s.scratch / "side_plain.exr")
    (folder / "side.cvr").unlink()
    got = frame(s.scratch / "side_missing.exr")
    expect_volume_shown(got, plain, "the embedded volume")
    _ch, meta = exr_channels(s.scratch / "side_missing.exr")
    note = str(meta.get("Note", ""))
    expect("CVR warning" in note and "side.cvr" in note, f"frame metadata note: {note!r}")
    layer_path = s.scratch / f"comp_layer_{scene.frame_current:04d}.exr"
    _lch, lmeta = exr_channels(layer_path)
    expect("side.cvr" in str(lmeta.get("cvr.warnings", "")), f"layer attributes {lmeta}")
    expect([v["name"] for v in json.loads(lmeta["cvr.volumes"])] == ["ball"], "layer volumes")
    expect("side.cvr" in scene.cvr.last_error, f"last_error {scene.cvr.last_error!r}")
    expect(not scene.render.use_stamp_note, "the render's note was not restored")
    b.data.objects.remove(side, do_unlink=True)
    frame(s.scratch / "side_removed.exr")
    expect(scene.cvr.last_error == "", f"warning kept after the fix: {scene.cvr.last_error!r}")


@check("install", groups=BOTH)
def check_no_second_openexr(s: Session) -> None:
    """After imports and renders no OpenEXR Python module nor a second OpenEXR/Imath
    library is loaded into Blender (the layer is written by core.image.exr_numpy)."""
    expect("OpenEXR" not in sys.modules, "the OpenEXR package was imported inside Blender")
    maps = Path("/proc/self/maps")
    if maps.is_file():
        libs = {line.split()[-1] for line in maps.read_text().splitlines() if "/" in line}
        bad = sorted(p for p in libs if "openexr.libs" in p.lower() or "OpenEXR.cpython" in p)
        expect(not bad, f"a second OpenEXR library is loaded: {bad}")


#: Every check in running order; per group: what tests/test_blender_package.py
#: (ORDER) and tests/test_blender_render.py (RENDER_ORDER) run.
ALL_ORDER = tuple(
    name for _i, name in sorted(enumerate(CHECKS), key=lambda item: (CHECKS[item[1]].rank, item[0]))
)
ORDER = tuple(n for n in ALL_ORDER if "package" in CHECKS[n].groups)
RENDER_ORDER = tuple(n for n in ALL_ORDER if "render" in CHECKS[n].groups)


# ---------------------------------------------------------------------------- driver


def _run_one(c: Check, session: Session) -> CheckResult:
    skipped = [n for n in c.needs if n in session.skipped]
    if skipped:
        return CheckResult(c.name, "skip", f"prerequisite skipped: {', '.join(skipped)}")
    missing = [n for n in c.needs if n not in session.passed]
    if missing:
        return CheckResult(c.name, "fail", f"prerequisite did not pass: {', '.join(missing)}")
    t0 = time.perf_counter()
    try:
        c.func(session)
    except Skip as e:
        session.skipped.add(c.name)
        return CheckResult(c.name, "skip", str(e), time.perf_counter() - t0)
    except BaseException as e:  # noqa: BLE001 - report every failure, keep going
        if isinstance(e, KeyboardInterrupt):
            raise
        detail = "".join(traceback.format_exception(e)).strip()
        return CheckResult(c.name, "fail", detail, time.perf_counter() - t0)
    session.passed.add(c.name)
    return CheckResult(c.name, "pass", "", time.perf_counter() - t0)


def plan(names: list[str]) -> list[str]:
    """``names`` plus their prerequisites (transitively), in the canonical order."""
    todo, wanted = list(names), set()
    while todo:
        name = todo.pop()
        if name not in wanted:
            wanted.add(name)
            todo.extend(CHECKS[name].needs)
    return [n for n in ALL_ORDER if n in wanted]


def _build_zip(out_dir: Path) -> Path:
    """Build the package from this checkout (without putting the repository on sys.path)."""
    path = Path(__file__).resolve().parents[1] / "cvr_addon" / "build.py"
    spec = importlib.util.spec_from_file_location("cvr_runner_build", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    zip_path = mod.build(out_dir)
    print(f"built {zip_path}")
    return zip_path


def _argv() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1 :] if "--" in argv else argv[1:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checks", nargs="*", help=f"default: all ({', '.join(ALL_ORDER)})")
    parser.add_argument("--group", choices=GROUPS, help="run the checks of one group")
    parser.add_argument("--zip", type=Path, help="the extension package to install")
    parser.add_argument("--scratch", type=Path, help="folder for files the checks write")
    parser.add_argument("--list", action="store_true", help="print the check names")
    args = parser.parse_args(_argv())
    if args.list:
        print("\n".join(ALL_ORDER))
        return 0
    unknown = [n for n in args.checks if n not in CHECKS]
    if unknown:
        parser.error(f"unknown checks {unknown}; known: {', '.join(ALL_ORDER)}")
    if args.zip is not None and not args.zip.is_file():
        parser.error(f"--zip {args.zip}: no such file (build it: python -m cvr_addon.build)")

    if "bpy" in sys.modules:  # inside a Blender binary: too late to isolate ourselves
        if not os.environ.get("BLENDER_USER_RESOURCES"):
            print(
                "refusing to run: set BLENDER_USER_RESOURCES to a scratch folder before "
                "starting Blender, or the checks would change your Blender setup",
                file=sys.stderr,
            )
            return 2
    made: list[str] = []  # temporary folders this run created, removed at the end
    if "bpy" not in sys.modules and not os.environ.get("BLENDER_USER_RESOURCES"):
        made.append(tempfile.mkdtemp(prefix="cvr-user-resources-"))
        os.environ["BLENDER_USER_RESOURCES"] = made[-1]
    t0 = time.perf_counter()
    import bpy  # noqa: F401  (after BLENDER_USER_RESOURCES is set)

    print(f"bpy {bpy.app.version_string} imported in {time.perf_counter() - t0:.2f} s")
    if args.scratch is None:
        made.append(tempfile.mkdtemp(prefix="cvr-scratch-"))
    scratch = args.scratch or Path(made[-1])
    scratch.mkdir(parents=True, exist_ok=True)
    failed = False
    try:
        zip_path = args.zip or _build_zip(scratch / "dist")
        session = Session(zip_path=zip_path.resolve(), scratch=scratch.resolve())
        if args.checks:
            names = plan(args.checks)
        elif args.group:
            names = list(ORDER if args.group == "package" else RENDER_ORDER)
        else:
            names = list(ALL_ORDER)
        for name in names:
            result = _run_one(CHECKS[name], session)
            failed |= result.status == "fail"
            print("\n" + encode_result(result), flush=True)
        for key, value in session.data.items():
            if key.endswith("_seconds"):
                print(f"timing {key} = {value:.3f}")
    finally:
        for folder in made:
            shutil.rmtree(folder, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    if "bpy" in sys.modules and sys.modules["bpy"].app.binary_path:
        # Blender binary: --python does not end Blender with the script's exit code.
        os._exit(code)
    sys.exit(code)
