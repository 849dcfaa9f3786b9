"""The layer loop's overlap-add (core.render.layers) against an independent per-window sum."""

import numpy as np
import pytest

from core.render import layers


def _naive(img, starts, box):
    """Each window added on a canvas holding all of them, then the box cut out."""
    r0, r1, c0, c1 = box
    _, ns, S_r, S_c = img.shape
    off = int(max(0, -starts.min()))
    size = off + int(max(starts.max(), r1, c1)) + max(S_r, S_c)
    full = np.zeros((ns, size, size), np.float64)
    for w, (c, r) in zip(img, starts, strict=True):
        full[:, off + r : off + r + S_r, off + c : off + c + S_c] += w
    return full[:, off + r0 : off + r1, off + c0 : off + c1]


@pytest.fixture(params=[True, False], ids=["add.at", "bincount"])
def fast_add_at(request, monkeypatch):
    """Both overlap-add implementations: ``np.add.at`` (NumPy >= 1.25) and ``bincount``."""
    monkeypatch.setattr(layers, "FAST_ADD_AT", request.param)
    return request.param


@pytest.mark.parametrize("q, S", [(4, (9, 11)), (8, (17, 17)), (3, (3, 3)), (5, (12, 7))])
@pytest.mark.parametrize("box", [(0, 60, 0, 70), (7, 31, 3, 29)])
def test_lattice_overlap_add_equals_the_plain_sum(q, S, box, fast_add_at):
    """Windows on a lattice of pitch q (some cells missing, windows wider than q, reaching
    past the box on every side, a layer of the orthographic base plane) equal the
    per-window sum, for contiguous images and for the fused projectors' transposed views
    (memory (slab, S_r, B, S_c))."""
    rng = np.random.default_rng(q)
    cells = np.array([(i, j) for i in range(-2, 12) for j in range(-1, 14)])
    cells = cells[rng.random(len(cells)) < 0.7]
    starts = cells * q + np.array([1, -3])  # (col, row)
    img = rng.standard_normal((len(starts), 2) + S).astype(np.float32)
    r0, r1, c0, c1 = box
    ref = _naive(img, starts, box)
    view = np.ascontiguousarray(img.transpose(1, 2, 0, 3)).transpose(2, 0, 1, 3)
    for images in (img, view, img.astype(np.float64)):
        out = np.zeros((2, r1 - r0, c1 - c0), np.float32)
        layers._overlap_add(images, starts, box, out)
        np.testing.assert_allclose(out, ref, atol=1e-4)
    # a target that is a view into a larger frame (not contiguous)
    frame = np.zeros((2, r1 - r0 + 5, c1 - c0 + 7), np.float32)
    layers._overlap_add(view, starts, box, frame[:, 2 : 2 + r1 - r0, 3 : 3 + c1 - c0])
    np.testing.assert_allclose(frame[:, 2 : 2 + r1 - r0, 3 : 3 + c1 - c0], ref, atol=1e-4)
    assert not frame[:, :2].any() and not frame[:, :, :3].any()


def test_overlap_add_off_the_lattice(fast_add_at):
    """Starts that are not on one lattice (a pinhole layer, or a shifted window) still sum."""
    rng = np.random.default_rng(3)
    starts = rng.integers(-5, 40, size=(30, 2))
    img = rng.standard_normal((30, 1, 6, 5)).astype(np.float32)
    box = (0, 40, 0, 40)
    out = np.zeros((1, 40, 40), np.float32)
    layers._overlap_add(img, starts, box, out)
    np.testing.assert_allclose(out, _naive(img, starts, box), atol=1e-4)


@pytest.mark.parametrize("transposed", [False, True])
def test_overlap_add_with_every_window_inside_the_box(fast_add_at, transposed):
    """The common case (every window inside the layer's box, a contiguous target): one
    in-place add per slab, with colliding windows."""
    rng = np.random.default_rng(5)
    starts = rng.integers(0, 30, size=(40, 2))
    img = rng.standard_normal((40, 3, 7, 9)).astype(np.float32)
    if transposed:
        img = np.ascontiguousarray(img.transpose(1, 2, 0, 3)).transpose(2, 0, 1, 3)
    box = (0, 37, 0, 39)
    out = np.ones((3, 37, 39), np.float32)
    layers._overlap_add(img, starts, box, out)
    np.testing.assert_allclose(out, 1.0 + _naive(img, starts, box), atol=1e-4)
