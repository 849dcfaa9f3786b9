"""End-to-end render accuracy at every framing: the default quality on real volumes.

Run from the repository root::

    .venv/bin/python -m benchmarks accuracy [--quick] [--out results/render]

For each shared volume (``headsq_ct``, ``mni152_t1``, ``bonsai``, and ``ironprot``,
``neghip``, ``nucleon``, which no setting was tuned on), compressed with
``EncodeSettings(block=8, psnr=45)``, and each case (an oblique view at 0.5, 1, 2 and 4
voxels per pixel with the X-ray, exponential, linear and colour-table transfer functions,
k = 1; a near-axis view at one voxel per pixel; the pinhole camera of the peers part at
512^2), the MSE on the 0..255 scale of the premultiplied colour (X-ray: of the image over
the reference's peak) against 4x4 rays per pixel at step 0.25 voxel through the
*original* volume, so compression error is included, as a user sees it.  Renderers: CVR's
default (``balanced``), ``fast``, decode + ray casting (``render_raycast``, one ray per
pixel at step 1: the compression and sampling floor), and the default with one of its
levers set back (:data:`LEVERS`: slabs of 2 voxels, slices at the pixel band, and for
X-ray a base plane at the pixels when zoomed out).  Times are single runs (the peers
part of the render benchmark times CVR against VTK).  The references are cached under
``results/tmp`` with the peers part's (they take minutes on the 256^3 volume).

Writes ``accuracy.md``, ``accuracy.json`` and ``accuracy.png`` (MSE against voxels per
pixel, one panel per volume) into ``--out``.  ``--quick``: the volumes block-averaged to
48 voxels a side and the 1 voxel-per-pixel cases.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from core.render import pipeline as render_mod
from core.render.camera import orthographic_view
from core.render.transfer import TransferFunction

from .bench_render import (
    PEER_DIR,
    PEER_SIDE,
    _peer_quick_volume,
    _peer_reference,
    _peer_views,
    encode,
    load,
    log,
)
from .common import git_state, machine_info, md_table, results_dir, write_json

ROOT = Path(__file__).resolve().parents[1]
VOLUMES = ("headsq_ct", "mni152_t1", "bonsai", "ironprot", "neghip", "nucleon")
FRAMINGS = (0.5, 1.0, 2.0, 4.0)
NEAR_AXIS = (0.05, 0.08, 1.0)
GOALS = {"xray": 1.0, "exponential": 7.07, "linear": 9.13, "table": 9.13}
_X = np.linspace(0.0, 1.0, 64)
TFS = {
    "xray": TransferFunction("xray", 1.0),
    "exponential": TransferFunction("exponential", 1.0),
    "linear": TransferFunction("linear", 1.0),
    "table": TransferFunction(
        "table",
        1.0,
        opacity_table=np.clip((_X - 0.15) / 0.6, 0.0, 1.0),
        color_table=np.stack([_X, 0.3 + 0.7 * _X**2, 1.0 - 0.6 * _X], axis=-1),
    ),
}
_BALANCED = render_mod.QUALITY_PRESETS["balanced"]
#: The default's levers, one field at a time: what each one buys is the MSE it adds back.
LEVERS = {
    "slabs of 2 voxels": replace(_BALANCED, slab_voxels=2.0),
    "slices at the pixel band": replace(_BALANCED, oversample=1),
    "X-ray plane at the pixels": replace(_BALANCED, max_spacing=np.inf),
}
RENDERERS = {
    "CVR balanced (default)": lambda cv, view, tf: render_mod.render(cv, view, tf),
    "CVR fast": lambda cv, view, tf: render_mod.render(cv, view, tf, quality="fast"),
    "decode + ray cast": lambda cv, view, tf: render_mod.render_raycast(cv, view, tf),
    **{
        f"default, {name}": lambda cv, view, tf, q=q: render_mod.render(cv, view, tf, quality=q)
        for name, q in LEVERS.items()
    },
}


def applies(label: str, tf_name: str) -> bool:
    """Whether renderer ``label`` runs for ``tf_name`` (a lever of X-ray's or of opacity's)."""
    if label.startswith("default, X-ray"):
        return tf_name == "xray"
    if label.startswith(("default, slabs", "default, slices")):
        return tf_name != "xray"  # X-ray composites no slabs and slices at the pixel band
    return True


def cases(shape, quick: bool) -> list[tuple[str, str, object, str]]:
    """``(case, camera, view, transfer function)`` of one volume."""
    out = []
    for ps in (1.0,) if quick else FRAMINGS:
        view = orthographic_view(shape, PEER_DIR, pixel_size=ps)
        out += [(f"{ps:g} voxel/px", "orthographic", view, tf) for tf in TFS]
    near = orthographic_view(shape, NEAR_AXIS, pixel_size=1.0)
    out += [("near-axis 1 voxel/px", "orthographic", near, tf) for tf in ("exponential", "linear")]
    if not quick:
        pin = _peer_views(shape, PEER_SIDE)["pinhole"]
        out += [(f"{PEER_SIDE}x{PEER_SIDE}", "pinhole", pin, tf) for tf in TFS]
    return out


def mse(img: np.ndarray, ref: np.ndarray, tf_name: str) -> float:
    if tf_name == "xray":
        return float(np.mean(((img[..., 0] - ref[..., 0]) * 255.0 / ref[..., 0].max()) ** 2))
    return float(np.mean((255.0 * (img[..., :3] - ref[..., :3].astype(np.float64))) ** 2))


def measure(quick: bool) -> list[dict]:
    rows = []
    for name in VOLUMES:
        arr = load(name)
        arr = _peer_quick_volume(arr) if quick else arr
        cv = encode(arr, 8)
        dens = ((arr - np.float32(cv.value_min)) / np.float32(cv.value_range)).astype(np.float32)
        for case, camera, view, tfk in cases(arr.shape, quick):
            tf = TFS[tfk]
            key = case.replace("near-axis ", "near_axis_") + ("_quick" if quick else "")
            ref = _peer_reference(name, key, tfk + ("_quick" if quick else ""), dens, view, tf)
            for label, fn in RENDERERS.items():
                if not applies(label, tfk):
                    continue
                t0 = time.perf_counter()
                out = fn(cv, view, tf)
                t = time.perf_counter() - t0
                img = out if isinstance(out, np.ndarray) else out.rgba
                row = {
                    "volume": name, "shape": list(arr.shape), "case": case, "camera": camera,
                    "tf": tfk, "image": [view.width, view.height], "renderer": label,
                    "t": t, "mse": mse(img, ref, tfk), "goal": GOALS[tfk],
                }  # fmt: skip
                rows.append(row)
                log(f"accuracy {name} {case} {camera} {tfk} {label}: MSE {row['mse']:.2f}")
    return rows


def report(res: dict) -> str:
    lines = [
        "# Render accuracy at every framing",
        "",
        f"Command (writes this file, `accuracy.json` and `accuracy.png`):\n\n    {res['command']}",
        "",
        f"Run {res['date']}, {res['seconds']:.0f} s; git revision in `accuracy.json`. "
        "MSE (0..255, premultiplied colour; X-ray: over the reference's peak) against 4x4 "
        "rays per pixel at step 0.25 voxel through the original volume, compression error "
        "included; volumes compressed with `EncodeSettings(block=8, psnr=45)`; k = 1. "
        "Goals: 1.0 X-ray, 7.07 exponential, 9.13 linear and colour table. Times are "
        "single runs on a shared machine (see `peers.md` for timings against VTK).",
        "",
    ]
    for name in dict.fromkeys(r["volume"] for r in res["rows"]):
        rs = [r for r in res["rows"] if r["volume"] == name]
        default = [r for r in rs if r["renderer"].startswith("CVR balanced")]
        worst = {
            tf: max(r["mse"] for r in default if r["tf"] == tf)
            for tf in dict.fromkeys(r["tf"] for r in default)
        }
        lines += [f"## {name} {tuple(rs[0]['shape'])}", ""]
        lines.append(
            "Worst default case per transfer function: "
            + ", ".join(f"{tf} {v:.2f} (goal {GOALS[tf]})" for tf, v in worst.items())
            + "."
        )
        lines.append("")
        head = ["case", "camera", "tf", "image", *RENDERERS, "goal"]
        table = []
        for key in dict.fromkeys((r["case"], r["camera"], r["tf"]) for r in rs):
            by = {r["renderer"]: r for r in rs if (r["case"], r["camera"], r["tf"]) == key}
            first = next(iter(by.values()))
            table.append(
                [*key, "x".join(map(str, first["image"]))]
                + [f"{by[k]['mse']:.2f} ({by[k]['t']:.2f} s)" if k in by else "" for k in RENDERERS]
                + [GOALS[key[2]]]
            )
        lines += [md_table(head, table), ""]
    if res.get("plot"):
        lines += [f"![MSE against voxels per pixel]({res['plot']})", ""]
    return "\n".join(lines)


def plot(res: dict, out: Path, suffix: str) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    names = list(dict.fromkeys(r["volume"] for r in res["rows"]))
    fig, axes = plt.subplots(1, len(names), figsize=(5.0 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        for tfk in TFS:
            rs = [
                r for r in res["rows"]
                if r["volume"] == name and r["tf"] == tfk and r["case"].endswith(" voxel/px")
                and not r["case"].startswith("near") and r["renderer"].startswith("CVR balanced")
            ]  # fmt: skip
            if rs:
                ax.plot([float(r["case"].split()[0]) for r in rs], [r["mse"] for r in rs],
                        marker="o", label=f"{tfk} (goal {GOALS[tfk]})")  # fmt: skip
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("voxels per pixel (oblique view)")
        ax.set_ylabel("MSE of the default quality (0..255)")
        ax.set_title(name)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(res["command"], fontsize=7)
    fig.tight_layout()
    fname = f"accuracy{suffix}.png"
    fig.savefig(out / fname, dpi=110)
    plt.close(fig)
    return fname


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small volumes, one framing")
    ap.add_argument("--out", default=str(ROOT / "results" / "render"))
    args = ap.parse_args(argv)
    out = results_dir(args.out)
    suffix = "_quick" if args.quick else ""
    t0 = time.perf_counter()
    res = {"machine": machine_info(), "git": git_state(), "date": time.strftime("%Y-%m-%d %H:%M")}
    res["rows"] = measure(args.quick)
    res["seconds"] = time.perf_counter() - t0
    res["command"] = ".venv/bin/python -m benchmarks accuracy" + "".join(
        f" {a}" for a in (argv if argv is not None else sys.argv[1:])
    )
    res["plot"] = plot(res, out, suffix)
    write_json(out / f"accuracy{suffix}.json", res)
    (out / f"accuracy{suffix}.md").write_text(report(res))
    log(f"wrote {out}/accuracy{suffix}.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
