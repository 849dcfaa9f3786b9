"""Throughput and compactness of the lossless stage (core.codec.entropy).

Run ``python benchmarks/bench_entropy.py`` (B=4096 rows of L=512 coefficients)
or ``--quick`` for a small smoke configuration.  The rows imitate quantized,
zig-zag ordered subcube spectra: two header integers, a large DC term, then
Laplacian AC coefficients whose scale decays along the zig-zag index, so most
of each row is zero.  Printed per data set:

* encode / decode-all / random-access decode throughput, in MB/s of int32
  rows and in million coefficients per second (best of ``--repeat`` runs);
* bits per nonzero coefficient and per coefficient, the Huffman table size,
  the Shannon bound of the same token alphabet (entropy of the symbols plus
  their extra bits, ``bound/nz``), so the Huffman overhead is visible, and the
  order-0 entropy of the raw coefficient values (``H0/coef``), the floor of a
  coder without run-length tokens.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.codec.entropy import decode_rows, encode_rows
from core.codec.rle import symbol_size, tokenize_rows


def make_rows(n_rows: int, length: int, decay: float, seed: int = 0) -> np.ndarray:
    """Synthetic quantized rows, int32 (n_rows, length).

    Columns 0-1: header integers (a step code in 0..4095 and a small count),
    column 2: DC (~N(2000, 500)), columns 3..: ``round(Laplace(scale_k))`` with
    ``scale_k = 40 * exp(-k / decay)``.
    """
    rng = np.random.default_rng(seed)
    rows = np.zeros((n_rows, length), dtype=np.int32)
    k = np.arange(length)
    scale = 40.0 * np.exp(-k / decay)
    rows[:] = np.round(rng.laplace(size=(n_rows, length)) * scale).astype(np.int32)
    head = min(length, 3)
    extra = np.stack(
        [
            rng.integers(0, 4096, n_rows),
            rng.integers(0, 16, n_rows),
            np.round(rng.normal(2000, 500, n_rows)),
        ],
        axis=1,
    ).astype(np.int32)
    rows[:, :head] = extra[:, :head]
    return rows


def best_time(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def shannon_bits(rows: np.ndarray) -> float:
    """Entropy of the token symbols (bits) plus all their extra bits, for the whole batch."""
    sym = tokenize_rows(rows).symbols
    counts = np.bincount(sym)
    p = counts[counts > 0] / sym.size
    return float(-(p * np.log2(p)).sum() * sym.size + symbol_size(sym).astype(np.int64).sum())


def order0_bits(rows: np.ndarray) -> float:
    """Order-0 entropy of the coefficient values (bits/coefficient): the best any
    coder treating coefficients as independent symbols could reach."""
    _, counts = np.unique(rows, return_counts=True)
    p = counts / rows.size
    return float(-(p * np.log2(p)).sum())


def bench(name: str, rows: np.ndarray, repeat: int, subset: float) -> dict:
    n_rows, length = rows.shape
    enc = encode_rows(rows)
    offsets, lengths = enc.bit_offsets, enc.bit_lengths
    out = decode_rows(enc.payload, offsets, enc.table, length, lengths)
    if not np.array_equal(out, rows):
        raise SystemExit(f"{name}: round trip failed")
    pick = np.random.default_rng(1).permutation(n_rows)[: max(1, int(subset * n_rows))]
    part = decode_rows(enc.payload, offsets[pick], enc.table, length, lengths[pick])
    if not np.array_equal(part, rows[pick]):
        raise SystemExit(f"{name}: random-access decode failed")
    t_enc = best_time(lambda: encode_rows(rows), repeat)
    t_dec = best_time(lambda: decode_rows(enc.payload, offsets, enc.table, length, lengths), repeat)
    t_sub = best_time(
        lambda: decode_rows(enc.payload, offsets[pick], enc.table, length, lengths[pick]), repeat
    )
    nnz = int(np.count_nonzero(rows))
    bits = int(lengths.sum(dtype=np.uint64))
    mb = rows.size * 4 / 1e6
    return {
        "data": name,
        "B x L": f"{n_rows}x{length}",
        "nz %": 100.0 * nnz / rows.size,
        "enc MB/s": mb / t_enc,
        "dec MB/s": mb / t_dec,
        "enc Mc/s": rows.size / t_enc / 1e6,
        "dec Mc/s": rows.size / t_dec / 1e6,
        f"rand {100 * subset:g}% ms": 1e3 * t_sub,
        "bits/nz": bits / max(nnz, 1),
        "bits/coef": bits / rows.size,
        "bound/nz": shannon_bits(rows) / max(nnz, 1),
        "H0/coef": order0_bits(rows),
        "ratio": rows.size * 32 / max(bits, 1),
        "table B": len(enc.table.to_bytes()),
        "max code": enc.table.max_length,
    }


def print_table(results: list[dict]) -> None:
    keys = list(results[0])
    cells = [
        [f"{r[k]:.2f}" if isinstance(r[k], float) else str(r[k]) for k in keys] for r in results
    ]
    widths = [max(len(k), *(len(c[i]) for c in cells)) for i, k in enumerate(keys)]
    print("  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True)))
    for c in cells:
        print("  ".join(v.rjust(w) for v, w in zip(c, widths, strict=True)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small configuration (smoke run)")
    ap.add_argument("--rows", type=int, default=None, help="B (default 4096, quick 64)")
    ap.add_argument("--length", type=int, default=None, help="L (default 512, quick 64)")
    ap.add_argument("--repeat", type=int, default=None, help="timing repeats (best of)")
    args = ap.parse_args(argv)
    n_rows = args.rows or (64 if args.quick else 4096)
    length = args.length or (64 if args.quick else 512)
    repeat = args.repeat or (1 if args.quick else 5)
    datasets = [("sparse", 12.0), ("medium", 40.0), ("dense", 400.0)]
    results = [
        bench(name, make_rows(n_rows, length, decay), repeat, subset=0.01)
        for name, decay in datasets
    ]
    print_table(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
