"""Regenerate the golden .cvr fixtures (run only when the format version changes on purpose).

    python tests/make_fixtures.py

Writes tests/fixtures/<name>.cvr and <name>.decoded.npy.  Every test run decodes
the committed .cvr files and compares with the committed arrays, so a change of
the file format or of the decoder can never slip in unnoticed.
"""

from pathlib import Path

import numpy as np

from core.codec import volume_codec as codec
from core.format import cvrfile
from core.volume import as_volume

HERE = Path(__file__).parent / "fixtures"


def volumes() -> dict[str, tuple[np.ndarray, codec.EncodeSettings]]:
    i, j, k = np.meshgrid(np.arange(12), np.arange(10), np.arange(9), indexing="ij")
    blob = (200 * np.exp(-((i - 5.5) ** 2 + (j - 4) ** 2 + (k - 4) ** 2) / 12)).astype(np.uint8)
    rng = np.random.default_rng(7)
    noise = rng.integers(-1000, 3000, size=(7, 6, 5)).astype(np.int16)
    return {
        "blob_psnr45_n4": (blob, codec.EncodeSettings(block=4, psnr=45.0)),
        "blob_bits10_n4_overlap": (blob, codec.EncodeSettings(block=4, bits=10, overlap=1)),
        "noise_int16_bits6_n3": (noise, codec.EncodeSettings(block=3, bits=6)),
    }


def main() -> None:
    HERE.mkdir(exist_ok=True)
    for name, (arr, s) in volumes().items():
        cv = codec.encode(as_volume(arr, spacing=(1.0, 0.5, 2.0), source=name), s)
        cvrfile.write(HERE / f"{name}.cvr", cv)
        np.save(HERE / f"{name}.decoded.npy", codec.decode(cv))
        print(name, (HERE / f"{name}.cvr").stat().st_size, "bytes")


if __name__ == "__main__":
    main()
