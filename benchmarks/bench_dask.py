"""Scaling out on Dask: one single-threaded process against two local worker processes.

    python -m benchmarks scaling --part dask [--side 512] [--with-1024] [--reps 3]
        [--out results/scaling]

The volume is the bonsai (shared data, 256^3 uint8) resampled to ``side^3`` with
``scipy.ndimage.zoom(order=1)`` and stored as a Zarr store in ``results/tmp/`` (chunks of
16 voxel rows, one encoder slab each; made once).  Three ways, each encode and render:

* ``1 process, threads=1``: the encoder's slab passes on the Zarr store in one process
  (:func:`core.codec.encoder.encode_slabs` with ``Workers(1)``), and
  :func:`core.render.render` with ``threads=1`` and ``early_termination=False`` (what the
  cluster computes), in a fresh child process each (its peak RSS is its own);
* ``2 workers``: a ``LocalCluster`` of 2 single-threaded worker processes on 127.0.0.1
  (:mod:`core.distributed`: the same slab tasks; the render cut into 2 parts of layers);
  peak RSS of each worker and of the client, worker-to-worker bytes from Dask's own
  counters, and the bytes that crossed the loopback interface during the run (all traffic
  on it, an upper bound of what moved between the client and the workers);
* ``plain command``: ``python -m core encode|render`` with every core (threads = CPU count;
  the encode reads the store into memory first; the render terminates rays early).

Each time is the median of ``--reps`` rounds (default 3), the three ways interleaved in
each round.  The view: orthographic, direction (0.3, 0.5, 0.81), 512x512, exponential k =
1, quality ``balanced``.  Settings: the default (8^3 DCT, 45 dB).  The load average of the
machine is recorded before and after: these figures come from a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VIEW_DIR = (0.3, 0.5, 0.81)
SIZE = 512


def _rss_mib() -> float:
    """Peak resident memory of this process, MiB: ``VmHWM`` of ``/proc/self/status`` (its
    own memory since it started; ``ru_maxrss`` keeps the peak of the process it was forked
    from, which made the store), else ``ru_maxrss`` (KiB on Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def make_store(side: int) -> Path:
    """The bonsai resampled to ``side^3`` as a Zarr store under results/tmp (made once)."""
    import zarr
    from scipy import ndimage

    from benchmarks.common import load_shared

    store = ROOT / "results" / "tmp" / f"bonsai{side}.zarr"
    if (store / "zarr.json").is_file():
        return store
    a = np.asarray(load_shared("bonsai"))
    big = ndimage.zoom(a.astype(np.float32), side / a.shape[0], order=1)
    big = np.clip(np.rint(big), 0, 255).astype(np.uint8)
    arr = zarr.create_array(str(store), shape=big.shape, chunks=(16, side, side), dtype="uint8",
                            overwrite=True)  # fmt: skip
    arr[:] = big
    return store


def _view(shape):
    from core.render.camera import fit_pixel_size, orthographic_view

    px = fit_pixel_size(shape, VIEW_DIR, (SIZE, SIZE))
    return orthographic_view(shape, VIEW_DIR, size=(SIZE, SIZE), pixel_size=px)


def _tf():
    from core.render.transfer import TransferFunction

    return TransferFunction("exponential", 1.0)


def child(mode: str, store: str, cvr: str) -> dict:
    """One single-threaded run in this (fresh) process: ``encode`` or ``render``."""
    from core.codec.encoder import encode_slabs
    from core.distributed.source import open_source
    from core.format import cvrfile
    from core.render import render
    from core.workers import Workers

    if mode == "encode":
        src, geo = open_source(store)
        t0 = time.perf_counter()
        cv = encode_slabs(src, geo, None, None, None, Workers(1))
        wall = time.perf_counter() - t0
        cvrfile.write(cvr, cv)
        return {"wall_s": wall, "peak_rss_mib": _rss_mib(), "bytes": os.path.getsize(cvr)}
    t0 = time.perf_counter()
    cv = cvrfile.read(cvr)
    out = render(cv, _view(cv.shape), _tf(), threads=1, early_termination=False)
    wall = time.perf_counter() - t0
    np.save(cvr + ".single.npy", out.rgba)
    return {"wall_s": wall, "peak_rss_mib": _rss_mib()}


def _run_child(mode: str, store: Path, cvr: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), CVR_THREADS="1", OMP_NUM_THREADS="1",
               OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")  # as Dask sets for its workers
    cmd = [sys.executable, "-m", "benchmarks.bench_dask", "--child", mode, str(store), str(cvr)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _loopback_bytes() -> int:
    import psutil

    lo = psutil.net_io_counters(pernic=True).get("lo")
    return int(lo.bytes_recv) if lo is not None else 0


def _worker_counters(dask_worker=None) -> dict:
    """Peak RSS and Dask's worker-to-worker transfer totals (``client.run`` hands the
    worker in)."""
    w = dask_worker
    return {
        "peak_rss_mib": _rss_mib(),
        "incoming": int(getattr(w, "transfer_incoming_bytes_total", 0)),
        "outgoing": int(getattr(w, "transfer_outgoing_bytes_total", 0)),
    }


def _cluster(store: Path, cvr: Path) -> dict:
    """Encode and render on 2 local single-threaded workers (startup timed apart)."""
    import distributed

    from core.distributed import encode_file, render
    from core.distributed.cluster import worker_environ
    from core.render.pipeline import RenderOptions

    t0 = time.perf_counter()
    with worker_environ():  # as `--dask local:N` starts its workers
        cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                           host="127.0.0.1", dashboard_address=None)  # fmt: skip
    with cluster, distributed.Client(cluster) as c:
        startup = time.perf_counter() - t0
        lo0 = _loopback_bytes()
        t0 = time.perf_counter()
        header = encode_file(str(store), cvr, client=c)
        enc = time.perf_counter() - t0
        lo1 = _loopback_bytes()
        t0 = time.perf_counter()
        out = render(cvr, _view(tuple(header["shape"])), _tf(), RenderOptions(), client=c, parts=2)
        ren = time.perf_counter() - t0
        lo2 = _loopback_bytes()
        workers = list(c.run(_worker_counters).values())
    single = np.load(str(cvr) + ".single.npy")
    return {
        "startup_s": startup, "encode_s": enc, "render_s": ren, "workers": workers,
        "client_peak_rss_mib": _rss_mib(), "loopback_encode": lo1 - lo0,
        "loopback_render": lo2 - lo1, "bytes": os.path.getsize(cvr),
        "render_max_diff": float(np.abs(out.rgba.astype(np.float64) - single).max()),
    }  # fmt: skip


def _plain(store: Path, cvr: Path) -> dict:
    """The plain multi-threaded commands, wall time of each process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("CVR_THREADS", None)
    times = {}
    for name, args in (("encode", ["encode", str(store), "-o", str(cvr)]),
                       ("render", ["render", str(cvr), "-o", str(cvr) + ".exr",
                                   "--size", f"{SIZE},{SIZE}", "--view-dir", "0.3,0.5,0.81"])):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "core", *args], env=env, check=True, cwd=ROOT,
                       capture_output=True)  # fmt: skip
        times[name] = time.perf_counter() - t0
    return times


def _median_into(last: dict, rounds: list[dict], keys: tuple[str, ...]) -> dict:
    """``last`` with each of ``keys`` replaced by its median over ``rounds`` (the list of
    every round's value kept beside it as ``KEY_all``)."""
    out = dict(last)
    for k in keys:
        values = [r[k] for r in rounds]
        out[k], out[f"{k}_all"] = float(np.median(values)), values
    return out


def run_side(side: int, reps: int) -> dict:
    """Every way for one volume side, ``reps`` interleaved rounds (medians reported)."""
    store = make_store(side)
    tmp = ROOT / "results" / "tmp"
    cvr1, cvr2, cvr3 = (tmp / f"dask{side}-{k}.cvr" for k in ("single", "cluster", "plain"))
    load = [os.getloadavg()]
    rounds = []
    for _ in range(reps):
        one = {m: _run_child(m, store, cvr1) for m in ("encode", "render")}
        os.replace(str(cvr1) + ".single.npy", str(cvr2) + ".single.npy")
        rounds.append((one, _cluster(store, cvr2), _plain(store, cvr3)))
    load.append(os.getloadavg())
    one = {m: _median_into(rounds[-1][0][m], [r[0][m] for r in rounds], ("wall_s",))
           for m in ("encode", "render")}  # fmt: skip
    two = _median_into(rounds[-1][1], [r[1] for r in rounds], ("encode_s", "render_s"))
    plain = _median_into(rounds[-1][2], [r[2] for r in rounds], ("encode", "render"))
    return {"side": side, "one": one, "two": two, "plain": plain, "load": load, "reps": reps,
            "same_file": _same_file(cvr1, cvr2), "cpus": os.cpu_count()}  # fmt: skip


def _same_file(a: Path, b: Path) -> bool:
    """Whether two .cvr files are equal but for the header's ``encode_seconds`` stat."""
    parts = []
    for p in (a, b):
        raw = p.read_bytes()
        h_len = int.from_bytes(raw[12:16], "little")
        header = json.loads(raw[40 : 40 + h_len])
        header["stats"].pop("encode_seconds")
        parts.append((header, raw[40 + h_len + 4 :]))
    return parts[0] == parts[1]


def table(rows: list[dict]) -> list[str]:
    out = [
        "| side | what | 1 process, threads=1 (s) | 2 workers (s) | speed-up | plain command, "
        "all cores (s) | peak RSS 1 process (MiB) | peak RSS per worker (MiB) |",
        "|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        rss = " / ".join(f"{w['peak_rss_mib']:.0f}" for w in r["two"]["workers"])
        for what in ("encode", "render"):
            t1, t2 = r["one"][what]["wall_s"], r["two"][f"{what}_s"]
            out.append(
                f"| {r['side']}^3 | {what} | {t1:.1f} | {t2:.1f} | {t1 / t2:.2f}x | "
                f"{r['plain'][what]:.1f} | {r['one'][what]['peak_rss_mib']:.0f} | {rss} |"
            )
    return out


def report(rows: list[dict], out: Path) -> None:
    (out / "dask.json").write_text(json.dumps({"rows": rows, "date": time.strftime(
        "%Y-%m-%d %H:%M")}, indent=1))  # fmt: skip
    lines = ["# Scaling out on Dask: 1 process against 2 local workers", "",
             "Command: `PYTHONPATH=. .venv/bin/python -m benchmarks scaling --part dask`. "
             + __doc__.split("\n\n", 2)[2].replace("\n", " "), ""] + table(rows) + [""]  # fmt: skip
    for r in rows:
        two = r["two"]
        mover = sum(w["incoming"] for w in two["workers"])
        lines += [
            f"{r['side']}^3: cluster startup {two['startup_s']:.1f} s (not in the times); "
            f"worker-to-worker transfers (Dask's counters) {mover:,} bytes; loopback traffic "
            f"during the encode {two['loopback_encode']:,} bytes and the render "
            f"{two['loopback_render']:,} bytes; client peak RSS {two['client_peak_rss_mib']:.0f} "
            f"MiB; .cvr {two['bytes']:,} bytes (the same file as one process's, "
            f"encode_seconds aside: {r['same_file']}); largest RGBA difference of the "
            f"2-worker render from the 1-process one {two['render_max_diff']:.1e}; load "
            f"average (1, 5, 15 min) "
            f"before {tuple(round(x, 2) for x in r['load'][0])}, after "
            f"{tuple(round(x, 2) for x in r['load'][1])} on {r['cpus']} CPUs.", ""]  # fmt: skip
    (out / "dask.md").write_text("\n".join(lines))
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--side", type=int, default=512)
    ap.add_argument("--with-1024", action="store_true", help="also 1024^3 (long)")
    ap.add_argument("--reps", type=int, default=3, help="interleaved rounds (medians)")
    ap.add_argument("--out", default=str(ROOT / "results" / "scaling"))
    ap.add_argument("--child", nargs=3, metavar=("MODE", "STORE", "CVR"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(*a.child)))
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = [run_side(s, max(1, a.reps)) for s in ([a.side, 1024] if a.with_1024 else [a.side])]
    report(rows, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
