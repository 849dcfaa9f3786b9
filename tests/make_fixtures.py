"""Add the golden .cvr fixtures of the current format version (never rewrites a file).

    python tests/make_fixtures.py

Writes tests/fixtures/v<major>/<name>.cvr and <name>.decoded.npy for the fixtures that
folder does not hold yet; existing files are left as they are.  Every test run decodes the
committed .cvr files of every version and compares with the committed arrays, so a change
of the file format or of the decoder can never slip in unnoticed, and an old version's
files stay readable.
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import codec
from core.format import cvrfile
from core.volume import as_volume

HERE = Path(__file__).parent / "fixtures" / f"v{cvrfile.VERSION[0]}"


def volumes() -> dict[str, tuple[np.ndarray, codec.EncodeSettings]]:
    i, j, k = np.meshgrid(np.arange(12), np.arange(10), np.arange(9), indexing="ij")
    blob = (200 * np.exp(-((i - 5.5) ** 2 + (j - 4) ** 2 + (k - 4) ** 2) / 12)).astype(np.uint8)
    rng = np.random.default_rng(7)
    noise = rng.integers(-1000, 3000, size=(7, 6, 5)).astype(np.int16)
    return {
        "blob_psnr45_n4": (blob, codec.EncodeSettings(block=4, psnr=45.0)),
        "blob_bits10_n4_overlap": (blob, codec.EncodeSettings(block=4, bits=10, overlap=1)),
        "noise_int16_bits6_n3": (noise, codec.EncodeSettings(block=3, bits=6)),
        "noise_int16_psnr35_n3": (noise, codec.EncodeSettings(block=3, psnr=35.0)),
        "blob_psnr50_n8": (blob, codec.EncodeSettings(block=8, psnr=50.0)),
    }


def format_major(s: codec.EncodeSettings) -> int:
    """The format version a volume encoded with ``s`` is written in."""
    return codec.transforms.transform(s.resolved().transform).format_major


def main() -> None:
    HERE.mkdir(parents=True, exist_ok=True)
    for name, (arr, s) in volumes().items():
        if format_major(s) != cvrfile.VERSION[0]:
            continue  # written in another version's folder
        cvr, decoded = HERE / f"{name}.cvr", HERE / f"{name}.decoded.npy"
        if cvr.exists() or decoded.exists():
            print(name, "kept (fixtures are append-only)")
            continue
        cv = codec.encode(as_volume(arr, spacing=(1.0, 0.5, 2.0), source=name), s)
        cvrfile.write(cvr, cv)
        np.save(decoded, codec.decode(cv))
        print(name, cvr.stat().st_size, "bytes")

if __name__ == "__main__":
    main()
