"""End-to-end accuracy of the default quality on the shared real volumes, at every framing.

Each case compresses a real volume (``psnr=45``, ``n=8``), renders it with the default
quality and compares with a 4x4-supersampled ray casting at step 0.25 of the *original*
volume (compression error included, as a user sees it): MSE on the 0..255 scale of the
premultiplied colour (X-ray: of the image over the reference's peak).  The volumes are
block means of the shared ones, at most :data:`SIDE` voxels a side, so that a case takes a
fraction of a second; block means keep the volume's own borders (air around a head), and
each of their voxels carries more structure than one of the full volume, so these errors
are above the full volumes' (``python -m benchmarks render --part accuracy``).  The bounds
are a little above what the renderer reaches: they hold it there, they are not its goal.

    python tests/test_accuracy_real.py      # prints every case's MSE and its bound
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_accuracy import NEAR_AXIS as BENCH_NEAR_AXIS  # noqa: E402
from benchmarks.bench_accuracy import PEER_DIR, TFS, _peer_quick_volume, mse  # noqa: E402
from core import codec  # noqa: E402
from core.render import pipeline as render  # noqa: E402
from core.render import raycast  # noqa: E402
from core.render.camera import orthographic_view  # noqa: E402
from core.render.perspective import framing_camera  # noqa: E402
from core.volume import as_volume  # noqa: E402

SIDE = 48
OBLIQUE, NEAR_AXIS = PEER_DIR, BENCH_NEAR_AXIS
VOLUMES = ("bonsai", "mni152_t1", "headsq_ct")
#: (view, voxels per pixel or "pinhole", transfer function): MSE bound per volume of
#: :data:`VOLUMES`, in that order.
BOUNDS = {
    ("oblique", 1.0, "xray"): (0.6, 0.3, 0.6),
    ("oblique", 4.0, "xray"): (1.0, 1.0, 1.0),
    ("oblique", 0.5, "exponential"): (8.5, 15.0, 4.0),
    ("oblique", 1.0, "exponential"): (8.5, 15.0, 4.0),
    ("oblique", 4.0, "exponential"): (4.0, 9.0, 2.0),
    ("oblique", 1.0, "linear"): (13.0, 21.0, 6.0),
    ("oblique", 1.0, "table"): (30.0, 36.0, 13.0),
    ("near-axis", 1.0, "exponential"): (15.0, 26.0, 7.0),
    ("oblique", "pinhole", "exponential"): (8.5, 15.0, 4.0),
}
CASES = [
    (vol, *case, bounds[v]) for case, bounds in BOUNDS.items() for v, vol in enumerate(VOLUMES)
]


_VOLUMES: dict[str, tuple] = {}


def volume(name: str, path: Path) -> tuple:
    """(original density in [0, 1], compressed volume) of a shared volume, cached."""
    if name not in _VOLUMES:
        a = _peer_quick_volume(np.load(path), SIDE)
        cv = codec.encode(as_volume(a), codec.EncodeSettings(block=8, psnr=45.0))
        dens = ((a - cv.value_min) / cv.value_range).astype(np.float32)
        _VOLUMES[name] = (dens, cv)
    return _VOLUMES[name]


def case_mse(dens: np.ndarray, cv, view_name: str, framing, tf_name: str) -> float:
    """MSE (0..255) of the default render of ``cv`` against the supersampled reference."""
    d = OBLIQUE if view_name == "oblique" else NEAR_AXIS
    if framing == "pinhole":
        view = framing_camera(dens.shape, d, diagonals=2.0, size=64)
    else:
        view = orthographic_view(dens.shape, d, pixel_size=float(framing))
    tf = TFS[tf_name]
    ref = raycast.supersampled(dens, view, tf, 4, step=0.25)
    return mse(render.render(cv, view, tf).rgba, ref, tf_name)


@pytest.mark.parametrize("name,view_name,framing,tf_name,bound", CASES)
def test_default_quality_stays_within_its_error_on_real_volumes(
    shared_data_dir, name, view_name, framing, tf_name, bound
):
    path = shared_data_dir / name / f"{name}.npy"
    if not path.is_file():
        pytest.skip(f"sample volume not found: {path}")
    dens, cv = volume(name, path)
    err = case_mse(dens, cv, view_name, framing, tf_name)
    assert err <= bound, f"{name} {view_name} {framing} {tf_name}: MSE {err:.2f} > {bound}"


def main() -> None:
    from conftest import shared_data_root

    for name, view_name, framing, tf_name, bound in CASES:
        dens, cv = volume(name, shared_data_root() / name / f"{name}.npy")
        err = case_mse(dens, cv, view_name, framing, tf_name)
        print(f"{name:10s} {view_name:9s} {framing!s:8s} {tf_name:12s} {err:7.3f} <= {bound}")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
