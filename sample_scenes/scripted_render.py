"""The CVR Python API in a few lines: everything volume-related goes through ``bpy.ops.cvr.*``.

Run with the bpy module or inside Blender (the extension is built from this
checkout and installed into an isolated user folder, see blender_setup.py)::

    python sample_scenes/scripted_render.py --out DIR [--volume FILE]
    blender --background --python sample_scenes/scripted_render.py -- --out DIR

In your own scripts, with the extension installed and enabled, only the part
inside :func:`render_volume` is needed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_setup  # noqa: E402


def render_volume(bpy, volume: Path, out: Path) -> None:
    """Import ``volume``, look at it with an orthographic camera and render the CVR layer."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    # Saved first, so '//' paths (preview .vdb, sidecars) land beside the .blend.
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "scripted.blend"))

    # 1. Import and compress (any reader format, or an existing .cvr file).
    bpy.ops.cvr.import_volume(filepath=str(volume), block=8, psnr=45.0)
    obj = bpy.context.active_object
    obj.cvr.transfer_function = "XRAY"  # the paper's Fourier projection: line integrals
    obj.cvr.k = 0.05

    # 2. A camera (plain bpy data; any camera the scene has would do).
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 1.2 * max(obj.dimensions)
    cam.data.clip_end = 10 * max(obj.dimensions)
    cam.location = (0.0, -3.0 * max(obj.dimensions), 0.0)
    cam.rotation_euler = (1.5708, 0.0, 0.0)  # look along +y
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 480, 360

    # 3. Render the volume layer: image "CVR Render", an OpenEXR file and a PNG preview.
    bpy.ops.cvr.render(filepath=str(out / "scripted_layer.exr"), write_png=True)

    # 4. A low-resolution viewport preview from the subcube means (no decoding).
    bpy.ops.cvr.build_preview()

    # 5. Composite with the scene on every F12 / animation render.
    bpy.ops.cvr.setup_compositing(mode="ALPHA_OVER")
    bpy.ops.wm.save_mainfile()


def main() -> int:
    argv = blender_setup.script_args()
    code = blender_setup.relaunch_isolated(str(Path(__file__).resolve()), argv)
    if code is not None:
        return code
    p = argparse.ArgumentParser(prog="scripted_render.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--volume", type=Path, help="default: the shared CT head")
    args = p.parse_args(argv)
    try:
        bpy = blender_setup.import_bpy()
        volume = (args.volume or blender_setup.headsq_path()).resolve()
        out = args.out.resolve()
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="cvr-sample-build-") as tmp:
            blender_setup.install_extension(Path(tmp))
        render_volume(bpy, volume, out)
    except (blender_setup.SetupError, RuntimeError) as e:  # RuntimeError: an ERROR report
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}/scripted_layer.exr, scripted_layer.png and scripted.blend")
    return 0


if __name__ == "__main__":
    blender_setup.exit_with(main())
