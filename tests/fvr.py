"""Whole-volume Fourier volume rendering (Malzbender 1993), the classic frequency-domain peer.

X-ray only: one 3-D FFT of the whole zero-padded volume, computed once; then per view one
central slice perpendicular to the view, interpolated trilinearly between the DFT samples,
and one inverse 2-D FFT (the Fourier projection-slice theorem, as in
:mod:`core.render.fourier_projection`, but for the whole volume at once).  A benchmark baseline,
not part of CVR: it needs the whole volume's spectrum in memory (complex64 of the padded
grid: ``8 * pad^3`` bytes per voxel) and gives no occlusion.

Frame: the views of :mod:`core.render.camera` (array-index space, pixel centre ``c + 1/2``).
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from core.render.camera import View


class WholeVolumeFVR:
    """Precomputed spectrum of one volume; :meth:`render` gives X-ray images of any view.

    Parameters
    ----------
    density : ndarray (n0, n1, n2)
        Normalised density, array-index order.
    pad : int
        Zero padding factor of the 3-D grid (2: the usual choice; it halves the spacing of
        the DFT samples the slice is interpolated between).
    precompensate : bool
        Divide the volume by the spatial window that trilinear interpolation in frequency
        multiplies it by (``prod sinc^2(x_a / P_a)`` about the grid origin) before the FFT,
        the usual correction of gridding methods.
    """

    def __init__(self, density: np.ndarray, pad: int = 2, precompensate: bool = True) -> None:
        d = np.asarray(density, np.float32)
        self.shape = d.shape
        self.P = tuple(int(scipy.fft.next_fast_len(pad * s)) for s in d.shape)
        # Centre the volume on the origin of the periodic grid: trilinear interpolation in
        # frequency multiplies space by a sinc^2 window centred there.
        self.c0 = np.array([s // 2 for s in d.shape])
        grid = np.zeros(self.P, np.complex64)
        if precompensate:
            for ax, (s, c, p) in enumerate(zip(d.shape, self.c0, self.P, strict=True)):
                shp = [1, 1, 1]
                shp[ax] = s
                d = d / (np.sinc((np.arange(s) - c) / p) ** 2).astype(np.float32).reshape(shp)
        grid[tuple(slice(0, s) for s in d.shape)] = d
        grid = np.roll(grid, tuple(-int(c) for c in self.c0), axis=(0, 1, 2))
        self.spectrum = scipy.fft.fftn(grid, workers=-1)
        self.nbytes = self.spectrum.nbytes

    def render(self, view: View, margin: int = 32) -> np.ndarray:
        """X-ray image (H, W) float32 of ``view``: line integrals of the density (voxels).

        ``margin`` pixels on each side of the image hold the ringing and the ghost images
        that the interpolation's window lets through before the periodic inverse FFT wraps
        them (measured on a 32x64x64 CT at 128^2: precompensated MSE 24.8 at 8 px, 8.7 at
        32 px).
        """
        M = view.pixel_to_index
        L = M[:3, :3]
        linv = np.linalg.inv(L)
        H, W = view.height, view.width
        S_r = int(scipy.fft.next_fast_len(H + 2 * margin))
        S_c = int(scipy.fft.next_fast_len(W + 2 * margin))
        w_r = np.fft.fftfreq(S_r)  # cycles per pixel
        w_c = np.fft.rfftfreq(S_c)
        k = w_c[None, :, None] * linv[0] + w_r[:, None, None] * linv[1]  # cycles per voxel
        P = np.asarray(self.P, np.float64)
        g = k * P
        base = np.floor(g)
        frac = (g - base).astype(np.float32)
        base = base.astype(np.int64)
        out = np.zeros(k.shape[:2], np.complex64)
        for corner in range(8):
            off = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            idx = (base + off) % self.P
            w = np.prod(np.where(off == 1, frac, 1 - frac), axis=-1)
            out += self.spectrum[idx[..., 0], idx[..., 1], idx[..., 2]] * w
        # the volume origin sits at -c0 in the centred grid; window pixel j has its centre
        # at image pixel j - margin, i.e. at p = M @ [j - margin + 1/2, ...]
        origin = M[:3, 3] + L[:, :2] @ np.array([0.5 - margin, 0.5 - margin])
        s0 = (linv @ (self.c0 - origin))[:2]  # where the grid origin projects (window px)
        phase = np.exp(-2j * np.pi * (w_c[None, :] * s0[0] + w_r[:, None] * s0[1]))
        scale = np.linalg.norm(L[:, 2]) / abs(np.linalg.det(L))
        img = scipy.fft.irfft2(out * phase * scale, s=(S_r, S_c), workers=-1)
        return img[margin : margin + H, margin : margin + W].astype(np.float32)
