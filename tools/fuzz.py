"""Long fuzz campaigns against the .cvr container and the volume file readers.

Usage::

    .venv/bin/python tools/fuzz.py [--minutes M] [--target cvr|npy|nrrd|nifti|mrc|tiff|raw|all]
                                   [--seed N] [--save DIR]

Runs the mutation engine of ``tests/test_fuzz.py`` (the same mutators, checks, time and
memory bounds and list of known failures) with a seeded ``random.Random`` for ``M``
minutes (default 1), round-robin over the chosen targets, then prints a table of inputs
tried, how they ended (rejected with a CvrError / accepted / known failure), distinct
failures and seconds, followed by one line per distinct failure.

A *failure* is an input that makes a reader raise anything but a CvrError subclass (for
``from_bytes``: CvrFormatError), run past the time bound, allocate more than the bound
derived from the input size, or decode an accepted .cvr to NaN/Inf voxels.  Failures
already reported (``KNOWN`` in ``tests/test_fuzz.py``, each with its regression test)
are counted in the ``known`` column.  ``--save DIR`` writes the first input of every
distinct new failure (and of every known one) to DIR for reproduction.

Exit status: 0 when no new failure was found, 1 otherwise, 2 on bad arguments.

Targets: ``cvr`` = ``cvrfile.from_bytes`` (+ decode of accepted files), the file readers
``read``/``read_header``/``read_subcube_spectrum`` and ``entropy.decode_rows``; the
others = ``core.io.formats.read`` on files written to a temporary folder (``nrrd``
covers attached, gzip and detached headers; ``nifti`` .nii and .nii.gz; ``tiff`` plain
and zlib).
"""

from __future__ import annotations

import argparse
import logging
import random
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import test_fuzz as tf  # noqa: E402  (the shared mutation engine and checks)

TARGETS = ("cvr", "npy", "nrrd", "nifti", "mrc", "tiff", "raw", "all")


@dataclass
class Tally:
    """What one sub-target saw."""

    inputs: int = 0
    rejected: int = 0  # a CvrError with a message (the contract)
    accepted: int = 0
    known: int = 0
    seconds: float = 0.0
    failures: dict = field(default_factory=dict)  # signature -> [count, message, saved path]
    known_hits: dict = field(default_factory=dict)  # regression test -> [count, saved path]


def _cases(target: str, work: Path) -> dict[str, Callable[[tf.Source], tuple]]:
    """Sub-target name -> function(source) returning (why, outcome, input bytes, suffix)."""
    groups = tf.TARGET_GROUPS if target == "all" else {target: tf.TARGET_GROUPS[target]}
    cases: dict[str, Callable] = {}
    if "cvr" in groups:
        seeds = tf.CVR_SEEDS

        def cvr_bytes(src):
            k = src.int(0, len(seeds) - 1)
            blob = tf.mutate_cvr(src, seeds[k], seeds[:k] + seeds[k + 1 :])
            return (*tf.check_cvr_bytes(blob), blob, ".cvr")

        def cvr_file(src):
            blob = tf.mutate_cvr(src, seeds[src.int(0, len(seeds) - 1)], seeds)
            return (*tf.check_cvr_file(blob, work / "m.cvr"), blob, ".cvr")

        def entropy_rows(src):
            return (*tf.check_decode_rows(src), b"", ".txt")

        cases.update({"cvr": cvr_bytes, "cvr-file": cvr_file, "decode_rows": entropy_rows})
    reader_seeds = tf.reader_seeds(work / "seeds")
    for group, names in groups.items():
        if group == "cvr":
            continue
        for name in names:
            if name not in reader_seeds:
                print(f"note: {name} skipped (its reader library is not installed)")
                continue
            seed = reader_seeds[name]
            others = [s.data for t, s in reader_seeds.items() if t != name]

            def reader(src, seed=seed, others=others):
                data = tf.mutate_reader_input(src, seed, others)
                return (*tf.check_reader(seed, data, work), data, "-" + seed.name)

            cases[name] = reader
    return cases


def _outcome_kind(why: str | None, out) -> str:
    if why is None:
        return "accepted" if out is None or out.exc is None else "rejected"
    return "known" if why.startswith("known:") else "failure"


def campaign(target: str, minutes: float, seed: int, save: Path | None) -> dict[str, Tally]:
    rng = random.Random(seed)
    src = tf.RandomSource(rng)
    with tempfile.TemporaryDirectory(prefix="cvr-fuzz-") as tmp:
        work = Path(tmp)
        cases = _cases(target, work)
        tallies = {name: Tally() for name in cases}
        deadline = time.monotonic() + 60.0 * minutes
        names = list(cases)
        i = 0
        while time.monotonic() < deadline:
            name = names[i % len(names)]
            i += 1
            t0 = time.perf_counter()
            why, out, data, suffix = cases[name](src)
            tally = tallies[name]
            tally.seconds += time.perf_counter() - t0
            tally.inputs += 1
            kind = _outcome_kind(why, out)
            if kind == "rejected":
                tally.rejected += 1
            elif kind == "accepted":
                tally.accepted += 1
            elif kind == "known":
                tally.known += 1
                test = why.split(":", 1)[1]
                hit = tally.known_hits.setdefault(test, [0, None])
                hit[0] += 1
                if save is not None and hit[1] is None and data:
                    hit[1] = _save(save, f"known-{name}-{len(tally.known_hits)}{suffix}", data)
            else:
                sig = tf.signature(name, why, out)
                entry = tally.failures.setdefault(sig, [0, why, None])
                entry[0] += 1
                if save is not None and entry[2] is None and data:
                    entry[2] = _save(save, f"new-{name}-{len(tally.failures)}{suffix}", data)
    return tallies


def _save(folder: Path, name: str, data: bytes) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    p = folder / name
    p.write_bytes(data)
    return str(p)


def report(tallies: dict[str, Tally], minutes: float) -> int:
    head = ("target", "inputs", "rejected", "accepted", "known", "distinct failures", "seconds")
    rows = [
        (
            name,
            t.inputs,
            t.rejected,
            t.accepted,
            t.known,
            len(t.failures),
            f"{t.seconds:.1f}",
        )
        for name, t in tallies.items()
    ]
    total = Tally()
    for t in tallies.values():
        total.inputs += t.inputs
        total.rejected += t.rejected
        total.accepted += t.accepted
        total.known += t.known
        total.seconds += t.seconds
    n_fail = sum(len(t.failures) for t in tallies.values())
    rows.append(
        (
            "total",
            total.inputs,
            total.rejected,
            total.accepted,
            total.known,
            n_fail,
            f"{total.seconds:.1f}",
        )
    )
    widths = [max(len(str(r[c])) for r in [head, *rows]) for c in range(len(head))]

    def line(r):
        return "  ".join(
            str(v).ljust(w) if c == 0 else str(v).rjust(w)
            for c, (v, w) in enumerate(zip(r, widths, strict=True))
        )

    print(f"fuzz campaign: {minutes:g} min")
    print(line(head))
    print("  ".join("-" * w for w in widths))
    for r in rows[:-1]:
        print(line(r))
    print("  ".join("-" * w for w in widths))
    print(line(rows[-1]))
    known = {}
    for t in tallies.values():
        for test, (count, path) in t.known_hits.items():
            k = known.setdefault(test, [0, path])
            k[0] += count
            k[1] = k[1] or path
    if known:
        print("\nknown failures (reported; see their regression tests in tests/test_fuzz.py):")
        for test, (count, path) in sorted(known.items()):
            print(f"  {count:6d}  {test}" + (f"  e.g. {path}" if path else ""))
    if n_fail:
        print("\nNEW distinct failures:")
        for t in tallies.values():
            for sig, (count, why, path) in t.failures.items():
                print(
                    f"  {count:6d}  {sig}\n          {why}"
                    + (f"\n          {path}" if path else "")
                )
    else:
        print("\nno new failures")
    return 1 if n_fail else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=1.0, help="campaign length (default 1)")
    p.add_argument("--target", choices=TARGETS, default="all", help="what to fuzz (default all)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: time-based)")
    p.add_argument("--save", type=Path, default=None, help="folder for failing inputs")
    a = p.parse_args(argv)
    if not a.minutes > 0:
        p.error("--minutes must be positive")
    seed = a.seed if a.seed is not None else int(time.time())
    print(f"seed {seed} (rerun with --seed {seed})", flush=True)
    for name in tf.QUIET_LOGGERS:
        logging.getLogger(name).setLevel(logging.CRITICAL)
    warnings.simplefilter("ignore")
    tallies = campaign(a.target, a.minutes, seed, a.save)
    return report(tallies, a.minutes)


if __name__ == "__main__":
    sys.exit(main())
