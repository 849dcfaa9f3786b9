"""Every render path against its stored golden image (tests/golden_renders.py).

A refactor that should not change images is held to them: the stored ``.cvr`` is rendered
again by each path and compared pixel by pixel.  The tolerance is float32 rounding of
sums that a BLAS or FFT may order differently on another CPU, not a visible change.
"""

from __future__ import annotations

import golden_renders
import numpy as np
import pytest

from core.format import cvrfile

VERSIONS = sorted(p for p in (golden_renders.FOLDER.parent).glob("v*") if p.is_dir())


@pytest.fixture(scope="module")
def stored():
    folder = golden_renders.FOLDER
    cv = cvrfile.read(folder / "volume.cvr")
    with np.load(folder / "images.npz") as data:
        return cv, {k: data[k] for k in data.files}


def test_every_path_has_a_golden_image(stored):
    _, ref = stored
    want = {f"{c}_{t}_{k}" for c in golden_renders.CASES for t in golden_renders.TFS
            for k in ("rgba", "depth")}  # fmt: skip
    assert want == set(ref)
    assert VERSIONS and VERSIONS[-1] == golden_renders.FOLDER


@pytest.mark.parametrize("tf", list(golden_renders.TFS))
@pytest.mark.parametrize("case", list(golden_renders.CASES))
def test_render_path_matches_its_golden_image(stored, case, tf):
    cv, ref = stored
    res = golden_renders.CASES[case](cv, golden_renders.TFS[tf])
    want = ref[f"{case}_{tf}_rgba"]
    assert res.rgba.shape == want.shape and res.rgba.dtype == np.float32
    scale = max(1.0, float(np.abs(want).max()))  # X-ray colour is an unbounded line integral
    np.testing.assert_allclose(res.rgba, want, rtol=0, atol=1e-6 * scale)
    depth = ref[f"{case}_{tf}_depth"]
    seen = np.isfinite(depth)
    np.testing.assert_array_equal(np.isfinite(res.depth), seen)
    # Depth is an opacity-weighted mean: where a pixel is nearly clear its weights are tiny
    # and their rounding moves it, so the difference counts by the pixel's opacity.
    alpha = want[..., 3][seen]
    assert np.all(alpha * np.abs(res.depth[seen] - depth[seen]) <= 1e-4)


def test_a_changed_image_is_caught(stored):
    """The comparison is not vacuous: another quality's image fails it."""
    cv, ref = stored
    res = golden_renders.CASES["ortho_fast"](cv, golden_renders.TFS["exponential"])
    with pytest.raises(AssertionError):
        np.testing.assert_allclose(
            res.rgba, ref["ortho_high_exponential_rgba"], rtol=0, atol=1e-6
        )
