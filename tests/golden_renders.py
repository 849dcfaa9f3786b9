"""Golden renders: one small image per render path, to hold "same image" refactors to it.

    python tests/golden_renders.py          # adds the files of a new version; never overwrites

``CASES`` names each render path the renderer can take (orthographic layers at every
quality, coarse levels of detail, the paper's per-subcube compositing, pinhole layers, an eye
inside the volume, the ray caster), each with X-ray and exponential shading.  The stored
``.cvr`` and images live in ``tests/fixtures/renders/v<N>/``; ``tests/test_golden_renders.py``
renders the stored ``.cvr`` again and compares.  A deliberate change of the images is a new
version folder, not an overwrite.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.codec import EncodeSettings, encode  # noqa: E402
from core.format import cvrfile  # noqa: E402
from core.render import (  # noqa: E402
    TransferFunction,
    orthographic_view,
    render,
    render_raycast,
)
from core.render.perspective import framing_camera, look_at  # noqa: E402
from core.volume import as_volume  # noqa: E402

VERSION = 2
FOLDER = Path(__file__).parent / "fixtures" / "renders" / f"v{VERSION}"
SHAPE = (24, 20, 28)
TFS = {"xray": TransferFunction("xray", 1.0), "exponential": TransferFunction("exponential", 2.0)}


def _volume() -> np.ndarray:
    g = np.indices(SHAPE).astype(np.float64)
    c = (np.array(SHAPE, float)[:, None, None, None] - 1) / 2
    r = np.sqrt(((g - c) ** 2).sum(0))
    ball = 150.0 / (1.0 + np.exp(r - 7.0))
    blob = 100.0 * np.exp(-((g[0] - 6) ** 2 + (g[1] - 14) ** 2 + (g[2] - 20) ** 2) / 10.0)
    return (ball + blob).astype(np.uint8)


def _ortho(quality: str, pixel: float = 1.0, compositing: str = "auto"):
    def run(cv, tf):
        view = orthographic_view(cv.shape, (0.3, 0.5, 0.81), pixel_size=pixel)
        return render(cv, view, tf, quality=quality, compositing=compositing)

    return run


def _pinhole(inside: bool):
    def run(cv, tf):
        if inside:
            centre = (np.array(cv.shape, float) - 1) / 2
            view = look_at(centre + (2.0, -1.0, -3.0), centre + (0.0, 0.0, 20.0), 40, 36, 24.0)
        else:
            view = framing_camera(cv.shape, (0.4, -0.3, 0.85), 2.0, 40)
        return render(cv, view, tf)

    return run


def _raycast(cv, tf):
    return render_raycast(cv, orthographic_view(cv.shape, (0.3, 0.5, 0.81)), tf)


CASES: dict[str, Callable] = {
    "ortho_fast": _ortho("fast"),
    "ortho_balanced": _ortho("balanced"),
    "ortho_high": _ortho("high"),
    "ortho_fast_coarse": _ortho("fast", pixel=4.0),  # a coarse level of detail
    "ortho_paper": _ortho("paper"),
    "ortho_balanced_subcubes": _ortho("balanced", compositing="subcubes"),
    "pinhole_layers": _pinhole(inside=False),
    "pinhole_inside": _pinhole(inside=True),
    "raycast": _raycast,
}


def images(cv) -> dict[str, np.ndarray]:
    """``{"<case>_<tf>_rgba": (H, W, 4), "<case>_<tf>_depth": (H, W)}`` for every case."""
    out = {}
    for case, run in CASES.items():
        for name, tf in TFS.items():
            res = run(cv, tf)
            out[f"{case}_{name}_rgba"] = res.rgba
            out[f"{case}_{name}_depth"] = res.depth
    return out


def main() -> int:
    if FOLDER.exists():
        print(f"{FOLDER} exists: golden renders are added as a new version, never rewritten")
        return 1
    FOLDER.mkdir(parents=True)
    cv = encode(as_volume(_volume(), source="golden"), EncodeSettings(block=4, psnr=45.0))
    cvrfile.write(FOLDER / "volume.cvr", cv)
    np.savez_compressed(FOLDER / "images.npz", **images(cvrfile.read(FOLDER / "volume.cvr")))
    print(f"wrote {FOLDER}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
