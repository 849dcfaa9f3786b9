"""The subcube transform codec (paper Sec. 2, Fig. 1), from transform to bits.

Map, in the order data passes through on encoding
-------------------------------------------------
``settings``      ``EncodeSettings`` (the codec's parameters, defaults, validation), callbacks
``blocks``        split a volume into n^3 subcubes (with optional overlap) and back
``transforms``    the stored transforms behind one interface: the orthonormal DCT-II (default)
                  and the paper's DHT; the DCT's separable map to the renderers' DHT spectra
``hartley``       the 3-D discrete Hartley transform of Eq. 12, batched over subcubes
``quantize``      quantization of the spectra (Eqs. 2-4), in zig-zag rows, and the table Q(u, v, w)
``rate_control``  the step: Eq. 4 codes (bits mode) or the PSNR-targeted step search
``zigzag``        the 3-D zig-zag order of a subcube's coefficients
``rle``           run-length tokens of zig-zag ordered rows (JPEG style)
``huffman``       length-limited canonical Huffman codes
``bitstream``     vectorized MSB-first bit packing and 64-bit window peeks
``entropy``       the lossless stage: run-length + Huffman coding of coefficient rows
``dc_plane``      the DCT codec's DC plane: 3-D Lorenzo residuals, coded apart
``model``         ``CompressedVolume``: what a .cvr file holds and the renderer reads
``encoder``       ``encode``: a volume to a ``CompressedVolume``, slab by slab
``spectra``       the renderer's reads: entropy-decoded rows and dequantized spectra
``decoder``       ``decode`` and ``decode_box``: voxels back (Fig. 1b)
"""

from . import transforms
from .blocks import MAX_BLOCK, MIN_BLOCK
from .decoder import MAX_DECODE_VOXELS, decode, decode_box
from .encoder import encode
from .model import CompressedVolume
from .rate_control import psnr
from .settings import BITS_RANGE, DEFAULT_BLOCK, DEFAULT_PSNR, PSNR_RANGE, EncodeSettings, max_pad
from .spectra import (
    crop_to_volume,
    decode_spectra,
    edge_subcubes,
    entropy_rows,
    prefix_coefficients,
    render_spectra,
    rows_to_spectra,
    spectra_from_rows,
)

__all__ = [
    "transforms",
    "CompressedVolume",
    "EncodeSettings",
    "DEFAULT_BLOCK",
    "DEFAULT_PSNR",
    "BITS_RANGE",
    "PSNR_RANGE",
    "MIN_BLOCK",
    "MAX_BLOCK",
    "max_pad",
    "MAX_DECODE_VOXELS",
    "encode",
    "decode",
    "decode_box",
    "decode_spectra",
    "entropy_rows",
    "spectra_from_rows",
    "rows_to_spectra",
    "render_spectra",
    "prefix_coefficients",
    "edge_subcubes",
    "crop_to_volume",
    "psnr",
]
