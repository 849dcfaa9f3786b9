"""The whole-volume Fourier volume rendering baseline (tests/fvr.py) against the spatial
line integrals."""

import numpy as np
from fvr import WholeVolumeFVR
from phantoms import blob_phantom

from core.render import raycast
from core.render.camera import orthographic_view


def _mse_refmax(img, ref):
    return float(np.mean((255.0 / ref.max() * (img - ref)) ** 2))


def test_fvr_approaches_line_integrals_with_padding():
    vol = blob_phantom((24, 20, 28), seed=4) / 100.0
    for v in [(0.3, 0.5, 0.8), (1, 1, 1), (0, 0, 1)]:
        view = orthographic_view(vol.shape, v)
        ref = raycast.line_integrals(vol, view, step=0.25)
        errs = [_mse_refmax(WholeVolumeFVR(vol, pad=p).render(view), ref) for p in (2, 4)]
        assert errs[1] < errs[0]
        assert errs[1] < 5.0
        # the slice's DC term is exact, so the whole window holds the volume's mass; the
        # image (the window less its margins) keeps all but the ringing (2.2 % measured)
        img = WholeVolumeFVR(vol, pad=4, precompensate=False).render(view)
        assert abs(img.sum() / ref.sum() - 1) < 0.03


def test_fvr_of_a_constant_slab_is_its_thickness():
    vol = np.zeros((16, 16, 16), np.float32)
    vol[:, :, 4:12] = 1.0  # 8 voxels thick along axis 2
    view = orthographic_view(vol.shape, (0, 0, 1))
    img = WholeVolumeFVR(vol, pad=4).render(view)
    centre = img[4:-4, 4:-4]
    np.testing.assert_allclose(centre, 8.0, atol=0.3)
