"""Measure CVR inside Blender on a 256 x 256 x 128 volume, against Cycles on the same volume.

    python sample_scenes/measure_blender.py --out DIR [--resolution 1920 1080]
        [--samples 1 4 16] [--no-full-size] [--camera ortho|persp]
    python sample_scenes/measure_blender.py --out DIR --import-only [--import-size 512]

``--import-only`` times File > Import alone on the bonsai of the shared data resampled to
``N^3`` uint8 (``scipy.ndimage.zoom``, order 1; needs SciPy), with the import's default
settings: ``bpy.ops.cvr.import_volume`` as a script calls it (synchronous), then the
background job the import dialog runs (``cvr_addon.import_job``, polled every 0.1 s as
the operator's timer does) up to its object; ``DIR/measurements.json`` gets both times,
the size, ratio and PSNR, the CPU count and the process's peak resident memory.

Volume: the MNI152 T1 brain of the shared data (189 x 233 x 197, 1 mm) cropped to
128 slices and zero-padded to 256 x 256 (array shape (128, 256, 256), uint8), so
the codec sees real anatomy.  In one Blender session (isolated user folder, the
extension built from this checkout):

1. ``bpy.ops.cvr.import_volume`` (read + encode) is timed;
2. an orthographic (or, with ``--camera persp``, a pinhole) camera frames the volume at
   the given resolution and
   ``bpy.ops.cvr.render`` is timed with the exponential transfer function:
   Fourier method with the scene's default settings (Balanced renders magnified views at
   full size; only High and ray casting resample them), Fourier with resampling switched
   off (``--no-full-size`` skips it; for Balanced the same path, a repeat), and ray
   casting at full size (decodes the whole volume);
3. the decoded volume becomes a Blender Volume object (OpenVDB grid ``density`` =
   normalised density D) with an emission + absorption material matching CVR's
   exponential model, and Cycles renders it on the CPU at each sample count (the first
   count twice: the first render, which syncs the scene and loads the grid, and a re-render).

CVR's model (per unit of index-space length, one voxel here): extinction
``sigma = k D`` and emitted colour ``C(D) sigma`` with ``C(D) = D``, composited
front to back.  In world units (``s`` = voxel size) that is a Volume Absorption of
black colour and density ``k D / s`` plus an Emission of white colour and strength
``D k D / s`` -- pure emission and absorption, no scattering, no lights.

Each image is compared with CVR's ray-cast image (decoded volume, trilinear,
one sample per voxel): RMS error relative to the image's peak and PSNR.  Results go
to ``DIR/measurements.json`` and the images to ``DIR/*.exr``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_setup  # noqa: E402

SHAPE = (128, 256, 256)
K = 0.25  # semi-transparent: where the macro-voxel model holds (33 dB vs ray casting)


def make_volume(path: Path):
    import numpy as np

    src = blender_setup.shared_data_dir() / "mni152_t1" / "mni152_t1.npy"
    if not src.is_file():
        raise blender_setup.SetupError(
            f"sample volume not found: {src} (set CVR_SHARED_DATA to the shared data folder)"
        )
    a = np.load(src)
    z0 = (a.shape[0] - SHAPE[0]) // 2
    a = a[z0 : z0 + SHAPE[0]]
    out = np.zeros(SHAPE, a.dtype)
    o1, o2 = (SHAPE[1] - a.shape[1]) // 2, (SHAPE[2] - a.shape[2]) // 2
    out[:, o1 : o1 + a.shape[1], o2 : o2 + a.shape[2]] = a
    np.save(path, out)
    return out


def make_bonsai(path: Path, n: int) -> None:
    """The shared bonsai (256^3) resampled to ``n^3`` uint8 (trilinear), saved as .npy."""
    import numpy as np

    try:
        from scipy import ndimage
    except ImportError:
        raise blender_setup.SetupError("--import-only needs SciPy: pip install scipy") from None
    src = blender_setup.shared_data_dir() / "bonsai" / "bonsai.npy"
    if not src.is_file():
        raise blender_setup.SetupError(
            f"sample volume not found: {src} (set CVR_SHARED_DATA to the shared data folder)"
        )
    a = np.load(src)
    zoomed = ndimage.zoom(a, [n / s for s in a.shape], order=1)
    np.save(path, np.clip(zoomed, 0, 255).astype(np.uint8))


def run_import(args) -> dict:
    """Time the synchronous import and the background job on the resampled bonsai."""
    import resource

    bpy = blender_setup.import_bpy()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"cpu_count": os.cpu_count(), "size": args.import_size}
    with tempfile.TemporaryDirectory(prefix="cvr-measure-") as tmp:
        work = Path(tmp)
        blender_setup.install_extension(work)
        jobs = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.import_job")
        op = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.import_operator")
        pipeline = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.pipeline")
        src = work / f"bonsai_{args.import_size}.npy"
        make_bonsai(src, args.import_size)
        bpy.ops.wm.read_homefile(use_empty=True)
        t0 = time.perf_counter()
        if bpy.ops.cvr.import_volume(filepath=str(src)) != {"FINISHED"}:
            raise blender_setup.SetupError(f"the import of {src} failed")
        res["import_sync_s"] = time.perf_counter() - t0
        s = bpy.context.active_object.cvr
        res.update(
            shape=list(s.shape),
            ratio=s.raw_bytes / s.compressed_bytes,
            psnr_db=s.psnr,
        )
        bpy.ops.wm.read_homefile(use_empty=True)
        t0 = time.perf_counter()
        job = jobs.ImportJob([pipeline.ImportRequest(path=str(src))])
        job.start()
        while job.step() == jobs.RUNNING:
            time.sleep(op.POLL_SECONDS)
        if job.step() != jobs.DONE:
            raise blender_setup.SetupError(f"the background import ended {job.step()}")
        op.add_volume_objects(bpy.context, job.results, "EMBEDDED", "AUTO")
        res["import_job_s"] = time.perf_counter() - t0
    res["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    (out / "measurements.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def compare(img, ref) -> dict:
    import numpy as np

    mse = float(np.mean((img[..., :3].astype(np.float64) - ref[..., :3]) ** 2))
    peak = float(ref[..., :3].max())
    return {
        "rel_rms": math.sqrt(mse) / peak if peak > 0 else float("nan"),
        "psnr_db": 10 * math.log10(peak * peak / mse) if mse > 0 else float("inf"),
    }


def read_rgba(exr_mod, path: Path):
    import numpy as np

    ch = exr_mod.read_exr(path)[0]
    names = [n for n in ("ViewLayer.Combined.", "") if f"{n}R" in ch][0]
    return np.stack([np.asarray(ch[names + c], np.float32) for c in "RGBA"], axis=-1)


def volume_material(bpy, k_world: float):
    mat = bpy.data.materials.new("CVR exponential model")
    if mat.node_tree is None:
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    for n in list(nodes):
        nodes.remove(n)  # no Principled BSDF: the volume only
    out = nodes.new("ShaderNodeOutputMaterial")
    attr = nodes.new("ShaderNodeAttribute")
    attr.attribute_name = "density"
    sigma = nodes.new("ShaderNodeMath")
    sigma.operation = "MULTIPLY"
    sigma.inputs[1].default_value = k_world
    links.new(attr.outputs["Fac"], sigma.inputs[0])
    emit_strength = nodes.new("ShaderNodeMath")
    emit_strength.operation = "MULTIPLY"
    links.new(attr.outputs["Fac"], emit_strength.inputs[0])
    links.new(sigma.outputs[0], emit_strength.inputs[1])
    absorb = nodes.new("ShaderNodeVolumeAbsorption")
    absorb.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    links.new(sigma.outputs[0], absorb.inputs["Density"])
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    links.new(emit_strength.outputs[0], emit.inputs["Strength"])
    add = nodes.new("ShaderNodeAddShader")
    links.new(absorb.outputs[0], add.inputs[0])
    links.new(emit.outputs[0], add.inputs[1])
    links.new(add.outputs[0], out.inputs["Volume"])
    return mat


def blender_volume(bpy, cvr_obj, density, spacing, work: Path):
    """A Volume object holding ``density`` where the CVR object shows its volume."""
    import numpy as np

    preview = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.preview")
    camera_map = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.camera_map")
    vdb = preview.openvdb_module()
    if vdb is None:
        raise blender_setup.SetupError("Blender's openvdb module cannot be imported")
    t0 = time.perf_counter()
    grid = vdb.FloatGrid()
    grid.copyFromArray(np.ascontiguousarray(np.transpose(density, (2, 1, 0))))
    grid.name = "density"
    m = camera_map.index_to_local(density.shape, spacing)[:, [2, 1, 0, 3]]  # vdb (x,y,z)=(i2,i1,i0)
    grid.transform = vdb.createLinearTransform(m.T.tolist())
    path = work / "measure_density.vdb"
    vdb.write(str(path), grids=[grid])
    seconds = time.perf_counter() - t0
    vol = bpy.data.volumes.new("Cycles volume")
    vol.filepath = str(path)
    vol.render.space = "WORLD"  # shader densities per world unit (see volume_material)
    obj = bpy.data.objects.new("Cycles volume", vol)
    obj.matrix_world = cvr_obj.matrix_world
    bpy.context.scene.collection.objects.link(obj)
    return obj, seconds


def run(args) -> dict:
    bpy = blender_setup.import_bpy()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"cpu_count": os.cpu_count(), "resolution": list(args.resolution), "k": args.k}
    with tempfile.TemporaryDirectory(prefix="cvr-measure-") as tmp:
        work = Path(tmp)
        blender_setup.install_extension(work)
        exr = importlib.import_module(f"{blender_setup.MODULE}.core.image.exr")
        codec = importlib.import_module(f"{blender_setup.MODULE}.core.codec")
        storage = importlib.import_module(f"{blender_setup.MODULE}.cvr_addon.storage")
        src = work / "mni_256x256x128.npy"
        make_volume(src)
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        t0 = time.perf_counter()
        bpy.ops.cvr.import_volume(filepath=str(src), block=8, psnr=45.0)
        res["import_encode_s"] = time.perf_counter() - t0
        obj = bpy.context.active_object
        s = obj.cvr
        res.update(
            shape=list(s.shape),
            raw_bytes=s.raw_bytes,
            compressed_bytes=s.compressed_bytes,
            ratio=s.raw_bytes / s.compressed_bytes,
            psnr_db=s.psnr,
        )
        obj.scale = (0.01, 0.01, 0.01)  # 1 mm voxels, 1 unit = 10 cm
        voxel = 0.01
        s.transfer_function, s.k = "EXPONENTIAL", args.k
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        if args.camera == "ortho":
            cam.data.type = "ORTHO"
            cam.data.ortho_scale = 2.9
        else:  # the same framing at the volume's centre: 2.9 units across at 6.2 units
            cam.data.type = "PERSP"
            cam.data.sensor_fit = "HORIZONTAL"
            cam.data.lens = cam.data.sensor_width * 6.2 / 2.9
        res["camera"] = args.camera
        cam.data.clip_end = 100.0
        cam.location = (1.2, -6.0, 1.0)
        from mathutils import Vector

        cam.rotation_euler = (Vector((0, 0, 0)) - cam.location).to_track_quat("-Z", "Y").to_euler()
        scene.collection.objects.link(cam)
        scene.camera = cam
        r = scene.render
        r.resolution_x, r.resolution_y = args.resolution
        r.resolution_percentage = 100
        bpy.context.view_layer.update()

        def cvr_render(name: str, **kw) -> dict:
            path = out / f"cvr_{name}.exr"
            t0 = time.perf_counter()
            bpy.ops.cvr.render(filepath=str(path), **kw)
            seconds = time.perf_counter() - t0
            attrs = exr.read_exr(path)[1]
            return {"seconds": seconds, "render_size": json.loads(attrs["cvr.render_size"])}

        s.method = "RAYCAST"
        scene.cvr.resample_magnified = False  # the reference: ray casting at full size
        res["cvr_raycast"] = cvr_render("raycast")
        scene.cvr.resample_magnified = True
        ref = read_rgba(exr, out / "cvr_raycast.exr")
        s.method = "FOURIER"
        res["cvr_fourier"] = cvr_render("fourier")
        res["cvr_fourier"].update(compare(read_rgba(exr, out / "cvr_fourier.exr"), ref))
        if args.full_size:
            scene.cvr.resample_magnified = False
            res["cvr_fourier_full_size"] = cvr_render("fourier_full_size")
            img = read_rgba(exr, out / "cvr_fourier_full_size.exr")
            res["cvr_fourier_full_size"].update(compare(img, ref))
            scene.cvr.resample_magnified = True
        s.method = "RAYCAST"  # (the ray caster's own cost, above, includes decoding)

        cv = storage.load_compressed(obj)
        density = (codec.decode(cv) - cv.value_min) / cv.value_range
        vol_obj, res["vdb_write_s"] = blender_volume(bpy, obj, density, cv.spacing, work)
        vol_obj.data.materials.append(volume_material(bpy, args.k / voxel))
        r.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.use_denoising = False
        scene.cycles.volume_step_rate = 1.0
        scene.cycles.volume_max_steps = 4096
        r.film_transparent = True
        world = bpy.data.worlds.new("Black")
        world.color = (0.0, 0.0, 0.0)
        scene.world = world
        r.use_compositing = False
        blender_setup.set_image_format(r.image_settings, "OPEN_EXR")
        r.image_settings.color_depth = "32"
        r.use_file_extension = False
        res["cycles"] = []
        for n in args.samples:
            scene.cycles.samples = n
            scene.cycles.use_adaptive_sampling = False
            r.filepath = str(out / f"cycles_{n}spp.exr")
            t0 = time.perf_counter()
            bpy.ops.render.render(write_still=True)
            entry = {"samples": n, "seconds": time.perf_counter() - t0}
            if not res["cycles"]:  # the first render syncs the scene and loads the grid
                t0 = time.perf_counter()
                bpy.ops.render.render(write_still=True)
                entry["rerender_s"] = time.perf_counter() - t0
            img = read_rgba(exr, out / f"cycles_{n}spp.exr")
            entry.update(compare(img, ref))
            entry["mean_ratio"] = float(img[..., :3].mean() / max(ref[..., :3].mean(), 1e-12))
            res["cycles"].append(entry)
            print(f"cycles {n} spp: {entry}", flush=True)
    (out / "measurements.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


def main() -> int:
    argv = blender_setup.script_args()
    code = blender_setup.relaunch_isolated(str(Path(__file__).resolve()), argv)
    if code is not None:
        return code
    p = argparse.ArgumentParser(prog="measure_blender.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--resolution", type=int, nargs=2, default=(1920, 1080), metavar=("W", "H"))
    p.add_argument("--samples", type=int, nargs="+", default=(1, 4, 16))
    p.add_argument("--no-full-size", dest="full_size", action="store_false")
    p.add_argument("--camera", choices=("ortho", "persp"), default="ortho")
    p.add_argument("--k", type=float, default=K, help=f"exponential gain (default {K})")
    p.add_argument("--import-only", action="store_true", help="time the import alone")
    p.add_argument("--import-size", type=int, default=512, help="edge of the resampled bonsai")
    args = p.parse_args(argv)
    if args.import_size < 8:
        p.error(f"--import-size {args.import_size}: at least 8")
    try:
        res = run_import(args) if args.import_only else run(args)
    except blender_setup.SetupError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    blender_setup.exit_with(main())
