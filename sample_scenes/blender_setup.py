"""Shared set-up of the sample scripts: an isolated Blender with the CVR extension installed.

Each sample runs either with the ``bpy`` module (``python sample_scenes/X.py``) or
inside a Blender binary (``blender --background --python sample_scenes/X.py -- ARGS``).
Blender must never touch the user's own configuration, so:

* with the ``bpy`` module, ``BLENDER_USER_RESOURCES`` is pointed at a new temporary
  folder before ``bpy`` is imported;
* inside a Blender binary, ``bpy`` is already loaded; unless ``BLENDER_USER_RESOURCES``
  is set, the script starts the same Blender again in the background with it set
  (:func:`relaunch_isolated`) and exits with that run's status.

The extension is built from this checkout (``cvr_addon/build.py``), installed into
the isolated ``user_default`` repository and enabled.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = [
    "REPO_ROOT",
    "MODULE",
    "script_args",
    "in_blender_binary",
    "relaunch_isolated",
    "import_bpy",
    "install_extension",
    "shared_data_dir",
    "headsq_path",
    "SetupError",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
MODULE = "bl_ext.user_default.cvr"


class SetupError(RuntimeError):
    """The sample cannot run here (missing data, Blender or build tool)."""


def script_args(argv: list[str] | None = None) -> list[str]:
    """The script's own arguments: those after ``--`` inside Blender, else ``sys.argv[1:]``."""
    argv = sys.argv if argv is None else argv
    return argv[argv.index("--") + 1 :] if "--" in argv else argv[1:]


def in_blender_binary() -> bool:
    """True when running inside a Blender executable (not the ``bpy`` module)."""
    mod = sys.modules.get("bpy")
    return bool(mod is not None and getattr(mod.app, "binary_path", ""))


def exit_with(code: int) -> None:
    """End the script with ``code``: ``--python`` does not end a Blender binary with the
    script's status, so there the process exits directly (after flushing stdout)."""
    sys.stdout.flush()
    if in_blender_binary():
        os._exit(code)
    sys.exit(code)


def relaunch_isolated(script: str, args: list[str]) -> int | None:
    """Inside a Blender binary without ``BLENDER_USER_RESOURCES``: run ``script`` again in a
    fresh background Blender with an isolated, deleted-afterwards user folder; returns its
    exit status.  Returns None when no relaunch is needed (go on in this process)."""
    if not in_blender_binary() or os.environ.get("BLENDER_USER_RESOURCES"):
        return None
    import bpy

    tmp = tempfile.mkdtemp(prefix="cvr-sample-user-")
    try:
        env = dict(os.environ, BLENDER_USER_RESOURCES=tmp)
        cmd = [bpy.app.binary_path, "--background", "--factory-startup", "--python", script]
        proc = subprocess.run([*cmd, "--", *args], env=env, check=False)
        return proc.returncode
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def import_bpy():
    """Import ``bpy`` with an isolated ``BLENDER_USER_RESOURCES`` (module mode)."""
    if "bpy" not in sys.modules and not os.environ.get("BLENDER_USER_RESOURCES"):
        os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="cvr-sample-user-")
    try:
        import bpy
    except ImportError as e:
        raise SetupError(
            f"the bpy module is not installed ({e}): pip install bpy, or run this script "
            "with blender --background --python SCRIPT -- ARGS"
        ) from None
    return bpy


def _build_module():
    path = REPO_ROOT / "cvr_addon" / "build.py"
    spec = importlib.util.spec_from_file_location("cvr_sample_build", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def install_extension(work_dir: Path) -> Path:
    """Build the package into ``work_dir`` and install + enable it; returns the zip."""
    import addon_utils
    import bpy

    build = _build_module()
    try:
        zip_path = build.build(Path(work_dir))
    except build.BuildError as e:
        raise SetupError(str(e)) from None
    result = bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo="user_default", enable_on_install=True
    )
    if result != {"FINISHED"} or not all(addon_utils.check(MODULE)):
        raise SetupError(f"the CVR extension did not install from {zip_path}")
    return zip_path


def shared_data_dir() -> Path:
    """The sample data: ``$CVR_SHARED_DATA`` or the repository's sibling ``shared/data``."""
    env = os.environ.get("CVR_SHARED_DATA")
    return Path(env).expanduser() if env else REPO_ROOT.parent / "shared" / "data"


def headsq_path() -> Path:
    """The quarter-resolution CT head; ``SetupError`` naming where it was looked for."""
    path = shared_data_dir() / "headsq_ct" / "quarter.nhdr"
    if not path.is_file():
        raise SetupError(
            f"sample volume not found: {path} (the shared sample data lives beside the "
            "repository in shared/data; set CVR_SHARED_DATA to its location)"
        )
    return path.resolve()


def set_image_format(settings, file_format: str, multilayer: bool = False) -> None:
    """Output format on an ``ImageFormatSettings`` for Blender 4.2 to 5.x: 5.0 split the
    media type (image / multilayer) from ``file_format``; 4.x names multilayer EXR
    ``OPEN_EXR_MULTILAYER``."""
    if hasattr(settings, "media_type"):
        settings.media_type = "MULTI_LAYER_IMAGE" if multilayer else "IMAGE"
        if not multilayer:
            settings.file_format = file_format
    else:
        settings.file_format = "OPEN_EXR_MULTILAYER" if multilayer else file_format
