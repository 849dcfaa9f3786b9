"""The Blender extension: manifest, build, package contents, and the add-on inside Blender.

Blender itself runs in one child process (tests/blender_runner.py, see
tests/blender_support.py); each of its checks is reported here as its own test.
The pure helpers of ``cvr_addon`` are tested directly, without bpy.
"""

from __future__ import annotations

import ast
import importlib.util
import math
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_runner  # noqa: E402
from blender_support import (  # noqa: E402
    REPO_ROOT,
    assert_run_complete,
    blender_unavailable_reason,
    check_result,
    run_checks,
)

from core.errors import CvrError, CvrFormatError, CvrInputError, CvrSettingsError
from cvr_addon import build as addon_build  # noqa: E402
from cvr_addon import chunks, formats, geometry  # noqa: E402

MANIFEST = REPO_ROOT / "blender_manifest.toml"
EXCLUDED_TOP = ("tests", ".ci", "benchmarks", "sample_scenes", "results", "docs", "dist", ".venv")


def _manifest() -> dict:
    with open(MANIFEST, "rb") as f:
        return tomllib.load(f)


def _blender_ext_module():
    try:
        tool = addon_build.find_blender_ext()
    except addon_build.BuildError as e:
        pytest.skip(str(e))
    spec = importlib.util.spec_from_file_location("cvr_test_blender_ext", tool)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def package_zip(tmp_path_factory) -> Path:
    """The package, built by the command line into a private folder."""
    try:
        addon_build.find_blender_ext()
    except addon_build.BuildError as e:
        pytest.skip(str(e))
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [sys.executable, "-m", "cvr_addon.build", "--out-dir", str(out)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    zip_path = Path(proc.stdout.strip().splitlines()[-1])
    assert zip_path == out / "cvr-0.1.0.zip"
    return zip_path


# ------------------------------------------------------------------ manifest and build


def test_manifest_fields():
    m = _manifest()
    assert m["schema_version"] == "1.0.0"
    assert (m["id"], m["version"], m["type"]) == ("cvr", "0.1.0", "add-on")
    assert m["name"] == "CVR Compressed Volumes"
    assert m["blender_version_min"] == "4.2.0"
    assert m["license"] == ["SPDX:GPL-3.0-or-later"]
    assert m["maintainer"].strip()
    tagline = m["tagline"]
    assert 0 < len(tagline) <= 64 and tagline[-1].isalnum()
    assert m["permissions"] == {
        "files": "Read volume files, write compressed volumes and rendered images"
    }
    assert addon_build.manifest_version() == m["version"]


def test_license_is_gpl3():
    text = (REPO_ROOT / "LICENSE").read_text(encoding="utf-8")
    assert "GNU GENERAL PUBLIC LICENSE" in text and "Version 3, 29 June 2007" in text
    assert "END OF TERMS AND CONDITIONS" in text and len(text) > 30000


@pytest.mark.blender  # matches with Blender's own extension tool, shipped in bpy
def test_exclude_patterns_keep_only_the_package():
    """The manifest's patterns, applied by Blender's own matcher, drop every development path."""
    matcher = _blender_ext_module().PathPatternMatch(_manifest()["build"]["paths_exclude_pattern"])
    dropped = [f"{d}/" for d in EXCLUDED_TOP] + [
        "pyproject.toml",
        "requirements-dev.txt",
        "requirements.txt",
        ".gitignore",
        ".git/",
        "core/__pycache__/",
        "core/codec.pyc",
        "cvr_addon/__pycache__/",
        "cvr_addon/build.py",
        "sample_scenes/head.blend",
        "scene.blend1",
        "cvr-0.1.0.zip",
    ]
    kept = [
        "__init__.py",
        "blender_manifest.toml",
        "LICENSE",
        "core/",
        "core/codec.py",
        "cvr_addon/",
        "cvr_addon/_core.py",
        "core/docs/",
        "cvr_addon/tests.py",
    ]
    assert [p for p in dropped if not matcher.test_path(p)] == []
    assert [p for p in kept if matcher.test_path(p)] == []


@pytest.mark.blender  # validates with Blender's own extension tool, shipped in bpy
def test_staged_folder_validates(tmp_path):
    src = addon_build.stage(tmp_path / "stage")
    assert (src / "__init__.py").read_text() == addon_build.ROOT_INIT
    out = addon_build.validate(src)
    assert "Success" in out


@pytest.mark.blender  # builds with Blender's own extension tool, shipped in bpy
def test_build_command_default_output():
    """``python -m cvr_addon.build`` writes dist/cvr-<version>.zip and validates it."""
    try:
        addon_build.find_blender_ext()
    except addon_build.BuildError as e:
        pytest.skip(str(e))
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "cvr_addon.build"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert Path(proc.stdout.strip().splitlines()[-1]) == REPO_ROOT / "dist" / "cvr-0.1.0.zip"
    assert (REPO_ROOT / "dist" / "cvr-0.1.0.zip").is_file()
    assert time.perf_counter() - t0 < 60


def test_build_reports_missing_tool(tmp_path, monkeypatch):
    monkeypatch.setattr(addon_build, "_bpy_scripts_dirs", lambda: [])
    monkeypatch.delenv("CVR_BLENDER_EXT", raising=False)
    with pytest.raises(addon_build.BuildError, match="blender_ext.py"):
        addon_build.find_blender_ext(tmp_path / "nope.py")
    tool = tmp_path / "blender_ext.py"
    tool.write_text("import sys; sys.exit(3)")
    assert addon_build.find_blender_ext(tool) == tool
    with pytest.raises(addon_build.BuildError, match="exit 3"):
        addon_build.validate(tmp_path, tool)


@pytest.mark.blender  # builds with Blender's own extension tool, shipped in bpy
def test_zip_contents(package_zip):
    with zipfile.ZipFile(package_zip) as z:
        names = set(z.namelist())
        root_init = z.read("__init__.py").decode()
        manifest = z.read("blender_manifest.toml")
    assert {"blender_manifest.toml", "__init__.py", "LICENSE"} <= names
    assert root_init == addon_build.ROOT_INIT
    assert manifest == MANIFEST.read_bytes()
    for pkg in ("core", "cvr_addon"):
        expected = {
            f"{pkg}/{p.name}" for p in (REPO_ROOT / pkg).glob("*.py") if p.name != "build.py"
        }
        assert expected <= names, expected - names
    assert "cvr_addon/build.py" not in names
    tops = {n.split("/", 1)[0] for n in names}
    assert tops == {
        "blender_manifest.toml",
        "__init__.py",
        "LICENSE",
        "core",
        "cvr_addon",
        "wheels",
    }
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    # exactly the manifest's wheels, all pure Python: no compiled module (OpenEXR above
    # all, whose library would clash with Blender's own) and so no platform restriction
    import tomllib

    meta = tomllib.loads(manifest.decode())
    listed = {w.removeprefix("./") for w in meta["wheels"]}
    assert {n for n in names if n.endswith(".whl")} == listed
    assert all(w.endswith("-none-any.whl") for w in listed), listed
    assert not [n for n in names if "openexr" in n.lower() or "imath" in n.lower()]
    assert "platforms" not in meta


@pytest.mark.blender  # builds with Blender's own extension tool, shipped in bpy
def test_zip_validates(package_zip):
    assert "Success" in addon_build.validate(package_zip)


# ------------------------------------------------------------------------ core purity


def _core_files() -> list[Path]:
    return sorted((REPO_ROOT / "core").rglob("*.py"))


def test_core_never_imports_scipy_or_bpy():
    """The core runs inside Blender, which has NumPy only: no SciPy (nor bpy) import anywhere."""
    bad = []
    for path in _core_files():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            elif (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", "") == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                mods = [str(node.args[0].value)]
            bad += [f"{path.name}: {m}" for m in mods if m.split(".")[0] in ("scipy", "bpy")]
    assert bad == []


def test_core_imports_with_scipy_blocked():
    names = [
        f"core.{p.stem}"
        for p in (REPO_ROOT / "core").glob("*.py")
        if p.stem not in ("__init__", "__main__")
    ]
    code = (
        "import sys; sys.modules['scipy'] = None; sys.modules['bpy'] = None\n"
        "import importlib\n"
        f"for n in {names!r}: importlib.import_module(n)\n"
        "print('ok')"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


def test_addon_package_imports_without_bpy():
    code = (
        "import sys; sys.modules['bpy'] = None\n"
        "import cvr_addon, cvr_addon._core, cvr_addon.build, cvr_addon.chunks\n"
        "import cvr_addon.formats, cvr_addon.geometry, cvr_addon.pipeline\n"
        "print(cvr_addon._core.core_package_name())"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "core"


def test_core_located_beside_the_addon_package(tmp_path):
    """Inside an extension (``bl_ext.<repo>.cvr.cvr_addon``) the sibling ``core`` is used."""
    spec = importlib.util.spec_from_file_location(
        "bl_ext_test.repo.cvr.cvr_addon._core", REPO_ROOT / "cvr_addon" / "_core.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.core_package_name() == "bl_ext_test.repo.cvr.core"
    with pytest.raises(ModuleNotFoundError, match="bl_ext_test"):
        mod.core_module("codec")


# ------------------------------------------------------------------------ pure helpers


def test_box_geometry_axes_and_normals():
    shape, spacing = (93, 64, 64), (1.5, 3.2, 3.2)
    assert geometry.box_dimensions(shape, spacing) == pytest.approx((204.8, 204.8, 139.5))
    verts, faces = geometry.box_geometry(shape, spacing)
    v = np.array(verts)
    assert v.shape == (8, 3) and len(faces) == 6
    assert np.allclose(v.min(0), [-102.4, -102.4, -69.75]) and np.allclose(v.mean(0), 0)
    assert sorted(i for f in faces for i in f) == sorted(list(range(8)) * 3)
    for f in faces:
        p = v[list(f)]
        normal = np.cross(p[1] - p[0], p[2] - p[1])
        assert np.dot(normal, p.mean(0)) > 0, f"face {f} points inwards"
    # voxel (0, 0, 0) sits half a voxel inside the -x -y -z corner; i2 runs along x
    assert geometry.voxel_center_local((0, 0, 0), shape, spacing) == pytest.approx(
        (-102.4 + 1.6, -102.4 + 1.6, -69.75 + 0.75)
    )
    a = np.array(geometry.voxel_center_local((0, 0, 1), shape, spacing))
    b = np.array(geometry.voxel_center_local((0, 0, 0), shape, spacing))
    assert a - b == pytest.approx((3.2, 0, 0))
    with pytest.raises(ValueError):
        geometry.box_geometry((0, 1, 1), (1, 1, 1))


def test_formats():
    from core.io import formats as io_formats

    assert set(formats.IMPORT_SUFFIXES) == {".cvr", *io_formats.SUPPORTED_EXTENSIONS}
    assert set(formats.RAW_SUFFIXES) <= set(io_formats.SUPPORTED_EXTENSIONS)
    for ext in (".cvr", ".nrrd", ".nii", ".mrc", ".tif", ".npy", ".raw"):
        assert f"*{ext}" in formats.filter_glob().split(";")
        assert ext in formats.file_handler_extensions().split(";")
    assert formats.full_suffix("/d/Brain.NII.GZ") == ".nii.gz"
    assert formats.volume_name("/d/Brain.NII.GZ") == "Brain"
    assert formats.volume_name("quarter.nhdr") == "quarter"
    assert formats.is_cvr_path("x.CVR") and not formats.is_cvr_path("x.cvr.npy")
    assert formats.is_raw_path("a.raw") and not formats.is_raw_path("a.nrrd")


@pytest.mark.parametrize("n", [0, 1, 6, 7, 8, 20])
def test_chunks_round_trip(n):
    data = bytes(range(n))
    group = chunks.to_chunks(data, chunk_bytes=7)
    assert group["count"] == math.ceil(n / 7)
    assert all(len(group[k]) <= 7 for k in group if k.isdigit())
    assert chunks.from_chunks(group) == data


def test_chunks_detect_damage():
    group = chunks.to_chunks(b"0123456789abcdef", chunk_bytes=5)
    bad = dict(group, **{"000001": b"XXXXX"})
    with pytest.raises(CvrFormatError, match="CRC"):
        chunks.from_chunks(bad)
    short = {k: v for k, v in group.items() if k != "000003"}
    with pytest.raises(CvrFormatError, match="incomplete"):
        chunks.from_chunks(short)
    with pytest.raises(CvrFormatError, match="damaged"):
        chunks.from_chunks(dict(group, size=3.0))
    with pytest.raises(ValueError):
        chunks.to_chunks(b"x", chunk_bytes=2**24)
    assert chunks.CHUNK_BYTES <= chunks.MAX_PROPERTY_BYTES < 2**24


def _ball(n: int = 16) -> np.ndarray:
    z, y, x = np.mgrid[:n, : n + 2, : n + 4].astype(np.float32)
    r = np.sqrt((z - n / 2) ** 2 + (y - n / 2) ** 2 + (x - n / 2) ** 2)
    return (100 * np.clip(1 - r / n * 1.5, 0, 1)).astype(np.float32)


@pytest.fixture
def pipeline():
    from cvr_addon import pipeline

    return pipeline


def test_pipeline_encodes_and_loads(pipeline, tmp_path):
    from core import codec
    from core.format import cvrfile

    src = tmp_path / "ball.npy"
    np.save(src, _ball())
    p = pipeline.prepare(pipeline.ImportRequest(str(src), block=4, psnr=40.0))
    assert p.reencoded and p.name == "ball" and p.shape == (16, 18, 20) and p.block == 4
    assert p.psnr >= 40.0 and p.raw_bytes == 16 * 18 * 20 * 4
    dec = codec.decode(cvrfile.from_bytes(p.data))
    assert codec.psnr(_ball(), dec) == pytest.approx(p.psnr, abs=1e-3)
    assert "ball: 16x18x20" in pipeline.summary(p)
    cvr_path = tmp_path / "ball.cvr"
    cvr_path.write_bytes(p.data)
    q = pipeline.prepare(pipeline.ImportRequest(str(cvr_path), block=32))
    assert not q.reencoded and q.data == p.data and q.block == 4
    b = pipeline.prepare(pipeline.ImportRequest(str(src), block=4, rate_mode="BITS", bits=6))
    assert b.compressed.settings.bits == 6


def test_pipeline_errors_are_cvr_errors(pipeline, tmp_path):
    src = tmp_path / "ball.npy"
    np.save(src, _ball(8))
    with pytest.raises(CvrInputError):
        pipeline.prepare(pipeline.ImportRequest(str(tmp_path / "missing.npy")))
    with pytest.raises(CvrSettingsError):
        pipeline.prepare(pipeline.ImportRequest(str(src), rate_mode="LOUD"))
    bad = tmp_path / "bad.cvr"
    bad.write_bytes(b"not a cvr file at all")
    with pytest.raises(CvrError):
        pipeline.prepare(pipeline.ImportRequest(str(bad)))


# ------------------------------------------------------------------ inside Blender


@pytest.fixture(scope="module")
def blender_run(package_zip):
    reason = blender_unavailable_reason()
    if reason:
        pytest.skip(reason)
    return run_checks(list(blender_runner.ORDER), package_zip)


@pytest.mark.blender
def test_blender_runner_exit_status(blender_run):
    assert_run_complete(blender_run, blender_runner.ORDER)


@pytest.mark.blender
@pytest.mark.parametrize("name", blender_runner.ORDER)
def test_in_blender(blender_run, name):
    check_result(blender_run, name)
