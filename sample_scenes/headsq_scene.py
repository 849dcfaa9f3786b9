"""Sample scene: the CT head rendered in compressed form, composited with a Cycles (or EEVEE) scene.

Run with the bpy module or inside Blender::

    python sample_scenes/headsq_scene.py --out DIR
    blender --background --python sample_scenes/headsq_scene.py -- --out DIR

Steps: isolated Blender user folder, build + install + enable the extension
(sample_scenes/blender_setup.py), import ``shared/data/headsq_ct/quarter.nhdr``
through ``bpy.ops.cvr.import_volume``, add a floor, a cube, a sphere, a sun and a
camera, colour the head with a Colour Ramp transfer function, composite the CVR
layer by depth (``bpy.ops.cvr.setup_compositing(mode="Z_COMBINE")``) and render
(F12: the render_pre handler renders the CVR layer first).

Writes ``DIR/composited.exr`` (linear float), ``DIR/composited.png``, the CVR layer
alone (``DIR/cvr_layer.exr`` + ``.png``), the scene (``DIR/headsq_scene.blend``) and
``DIR/timings.json``.  Cycles at low samples is the default engine: EEVEE works
headless but compiles its shaders on the CPU first (about a minute, measured), see
``--engine``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_setup  # noqa: E402

# (position, (r, g, b, a)) over normalised CT density (0 = air, ~0.27 = soft tissue,
# >= ~0.4 = bone); alpha is the opacity per voxel of path length.
HEAD_RAMP = (
    (0.0, (0.0, 0.0, 0.0, 0.0)),
    (0.2, (0.85, 0.45, 0.35, 0.0)),
    (0.25, (0.85, 0.45, 0.35, 0.015)),
    (0.33, (0.9, 0.55, 0.45, 0.02)),
    (0.42, (1.0, 0.95, 0.85, 0.35)),
    (1.0, (1.0, 1.0, 1.0, 0.8)),
)


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="headsq_scene.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--engine", choices=("CYCLES", "EEVEE"), default="CYCLES")
    p.add_argument("--samples", type=int, default=16, help="Cycles samples (default 16)")
    p.add_argument("--resolution", type=int, nargs=2, default=(960, 540), metavar=("W", "H"))
    p.add_argument("--mode", choices=("Z_COMBINE", "ALPHA_OVER"), default="Z_COMBINE")
    return p.parse_args(argv)


def material(bpy, name: str, colour, roughness: float = 0.5):
    mat = bpy.data.materials.new(name)
    if not mat.node_tree:  # Blender 4.x creates the tree on demand
        mat.use_nodes = True
    bsdf = next(n for n in mat.node_tree.nodes if n.bl_idname == "ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    return mat


def add_mesh(bpy, kind: str, name: str, location, size: float, mat):
    if kind == "CUBE":
        bpy.ops.mesh.primitive_cube_add(size=size, location=location)
    elif kind == "SPHERE":
        bpy.ops.mesh.primitive_uv_sphere_add(radius=size, location=location, segments=48)
        bpy.ops.object.shade_smooth()
    else:
        bpy.ops.mesh.primitive_plane_add(size=size, location=location)
    obj = bpy.context.active_object
    obj.name = name
    obj.data.materials.append(mat)
    return obj


def look_at(obj, target) -> None:
    from mathutils import Vector

    direction = Vector(target) - obj.location
    obj.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def build_scene(bpy, head_path: Path, args) -> tuple:
    """The scene around the imported head; returns (head object, import seconds)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    t0 = time.perf_counter()
    bpy.ops.cvr.import_volume(filepath=str(head_path), psnr=45.0, unit="MILLIMETRE")
    import_seconds = time.perf_counter() - t0
    head = bpy.context.active_object
    # The file's spacing is in millimetres, imported as 1 mm = 0.001 scene units (metres).
    # Stand the head on the floor.
    head.location = (0.0, 0.0, head.dimensions.z / 2 + 0.005)
    # Slice 1 of the file is the top of the head: turn it upright, the face along -y.
    head.rotation_euler = (math.pi, 0.0, math.radians(160.0))
    s = head.cvr
    s.transfer_function = "TABLE"
    ramp = s.ramp.color_ramp
    while len(ramp.elements) > 1:
        ramp.elements.remove(ramp.elements[-1])
    ramp.elements[0].position, ramp.elements[0].color = HEAD_RAMP[0]
    for pos, colour in HEAD_RAMP[1:]:
        ramp.elements.new(pos).color = colour
    s.k = 1.0
    # Balanced, at full size: the base plane stays at the voxels and the magnified warp is
    # bilinear, so the head is sharp and its silhouette clean (High is resampled from a
    # one-voxel-per-pixel render here, visibly blurrier, for the same 0.5 s).  Balanced's
    # faint halo in the air (README, Qualities) shows here only as a barely visible stepped
    # line at alpha 0.0005-0.01 (looked at in composited.png)
    s.quality = "BALANCED"

    add_mesh(bpy, "PLANE", "Floor", (0, 0, 0), 3.0, material(bpy, "Floor", (0.5, 0.5, 0.55)))
    add_mesh(bpy, "CUBE", "Cube", (0.22, 0.1, 0.05), 0.1, material(bpy, "Red", (0.8, 0.1, 0.08)))
    add_mesh(
        bpy, "SPHERE", "Sphere", (0.12, -0.16, 0.04), 0.04, material(bpy, "Blue", (0.1, 0.2, 0.8))
    )
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.rotation_euler = (math.radians(40), math.radians(15), math.radians(30))
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("World")
    scene.world = world
    world.color = (0.05, 0.05, 0.06)
    if world.node_tree is None:
        world.use_nodes = True
    bg = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0.05, 0.05, 0.06, 1.0)

    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.data.lens = 45.0
    cam.data.clip_start = 0.01
    scene.collection.objects.link(cam)
    cam.location = (0.3, -0.5, 0.22)
    look_at(cam, (0.03, 0.0, 0.075))
    scene.camera = cam

    r = scene.render
    r.resolution_x, r.resolution_y = args.resolution
    r.resolution_percentage = 100
    if args.engine == "CYCLES":
        r.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = args.samples
        scene.cycles.use_denoising = True
    else:
        r.engine = next(
            e.identifier
            for e in r.bl_rna.properties["engine"].enum_items
            if e.identifier.startswith("BLENDER_EEVEE")
        )
    scene.cvr.output_path = str(args.out / "cvr_layer.exr")
    scene.cvr.write_png = True
    return head, import_seconds


def save_render(bpy, scene, path: Path, fmt: str) -> None:
    settings = scene.render.image_settings
    blender_setup.set_image_format(settings, fmt)
    settings.color_depth = "32" if fmt == "OPEN_EXR" else "8"
    if fmt == "PNG":
        settings.color_mode = "RGBA"
    bpy.data.images["Render Result"].save_render(str(path), scene=scene)


def run(args: argparse.Namespace) -> dict:
    bpy = blender_setup.import_bpy()
    head_path = blender_setup.headsq_path()
    args.out = args.out.resolve()
    args.out.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    with tempfile.TemporaryDirectory(prefix="cvr-sample-build-") as tmp:
        t0 = time.perf_counter()
        blender_setup.install_extension(Path(tmp))
        timings["build_and_install_s"] = time.perf_counter() - t0
    head, timings["import_encode_s"] = build_scene(bpy, head_path, args)
    scene = bpy.context.scene
    bpy.ops.cvr.setup_compositing(mode=args.mode)  # also turns on Render with Scene
    t0 = time.perf_counter()
    bpy.ops.render.render()  # the render handlers render the CVR layer first
    timings[f"{args.engine.lower()}_render_with_layer_s"] = time.perf_counter() - t0
    if scene.cvr.last_error:
        raise blender_setup.SetupError(f"the CVR layer failed: {scene.cvr.last_error}")
    exr = importlib.import_module(f"{blender_setup.MODULE}.core.image.exr")
    attrs = exr.read_exr(args.out / "cvr_layer.exr")[1]
    timings["cvr_layer_s"] = float(attrs["cvr.render_seconds"])
    timings["cvr_layer_render_size"] = json.loads(attrs["cvr.render_size"])
    save_render(bpy, scene, args.out / "composited.exr", "OPEN_EXR")
    save_render(bpy, scene, args.out / "composited.png", "PNG")
    bpy.ops.wm.save_as_mainfile(filepath=str(args.out / "headsq_scene.blend"))
    w, h = args.resolution
    timings.update(
        engine=args.engine,
        resolution=[w, h],
        samples=args.samples if args.engine == "CYCLES" else None,
        head=head.name,
        compressed_bytes=head.cvr.compressed_bytes,
        psnr_db=head.cvr.psnr,
    )
    (args.out / "timings.json").write_text(json.dumps(timings, indent=2) + "\n")
    return timings


def main() -> int:
    argv = blender_setup.script_args()
    code = blender_setup.relaunch_isolated(str(Path(__file__).resolve()), argv)
    if code is not None:
        return code
    args = parse(argv)
    t0 = time.perf_counter()
    try:
        timings = run(args)
    except blender_setup.SetupError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(timings, indent=2))
    print(
        f"wrote {args.out}/composited.exr, composited.png, cvr_layer.exr/.png "
        f"in {time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    blender_setup.exit_with(main())
