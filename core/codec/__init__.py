"""The subcube transform codec (paper Sec. 2, Fig. 1), from transform to bits.

Map, in the order data passes through on encoding
-------------------------------------------------
``blocks``        split a volume into n^3 subcubes (with optional overlap) and back
``hartley``       the 3-D discrete Hartley transform of Eq. 12, batched over subcubes
``quantize``      quantization of the spectra (Eqs. 2-4) and the table Q(u, v, w)
``zigzag``        the 3-D zig-zag order of a subcube's coefficients
``rle``           run-length tokens of zig-zag ordered rows (JPEG style)
``huffman``       length-limited canonical Huffman codes
``bitstream``     vectorized MSB-first bit packing and 64-bit window peeks
``entropy``       the lossless stage: run-length + Huffman coding of coefficient rows
``volume_codec``  ``EncodeSettings``, ``CompressedVolume``, ``encode``, ``decode`` and the
                  renderer's reads of dequantized spectra
"""

from .volume_codec import CompressedVolume, EncodeSettings, decode, encode

__all__ = ["CompressedVolume", "EncodeSettings", "decode", "encode"]
