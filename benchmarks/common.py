"""Shared helpers for the benchmarks: machine description, timing, tables, result folders.

Nothing here is timed or asserted by the tests; the helpers only make every
benchmark report the same facts the same way:

* :func:`machine_info` -- CPU model, usable cores, Python/NumPy/SciPy versions,
  BLAS and FFT backends (from ``numpy.show_config`` and, when installed,
  ``threadpoolctl``);
* :func:`median_time` -- median wall time of R runs after warm-up runs;
* :func:`md_table` -- a GitHub-markdown table from rows of cells;
* :func:`results_dir`, :func:`write_json`, :func:`read_json` -- the output folder;
* :func:`shared_data_root`, :func:`load_shared` -- the sample volumes that live beside
  the repository (``$CVR_SHARED_DATA`` or ``<repo>/../shared/data``);
* :func:`blob_phantom`, :func:`skewed_view` (from ``tests/phantoms.py``) -- the small
  synthetic volume and the skewed view that the render tests and the layer measurements
  share; :func:`look_at`, :func:`framing_camera` (from :mod:`core.render.perspective`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from core.render.perspective import framing_camera, look_at
from tests.phantoms import blob_phantom, skewed_view

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA_ENV = "CVR_SHARED_DATA"

__all__ = [
    "ROOT",
    "blob_phantom",
    "framing_camera",
    "look_at",
    "skewed_view",
    "git_state",
    "machine_info",
    "machine_md",
    "median_time",
    "md_table",
    "fmt",
    "geomean",
    "results_dir",
    "write_json",
    "read_json",
    "shared_data_root",
    "load_shared",
]


# --------------------------------------------------------------------------- machine


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _blas_info() -> str:
    try:
        cfg = np.show_config(mode="dicts")
        blas = cfg["Build Dependencies"]["blas"]
        text = f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
        conf = str(blas.get("openblas configuration", ""))
        if "MAX_THREADS=" in conf:
            text += f" (MAX_THREADS={conf.split('MAX_THREADS=')[1].split()[0]})"
        return text
    except Exception:  # noqa: BLE001 - older/newer NumPy: the description is best effort
        return "unknown"


def _simd_info() -> str:
    try:
        simd = np.show_config(mode="dicts").get("SIMD Extensions", {})
        found = simd.get("found", [])
        return ", ".join(found[-4:]) if found else "unknown"
    except Exception:  # noqa: BLE001
        return "unknown"


def _threadpools() -> str:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return "threadpoolctl not installed"
    pools = threadpool_info()
    if not pools:
        return "none found"
    return "; ".join(
        f"{p.get('internal_api')} {p.get('version')} x{p.get('num_threads')}" for p in pools
    )


def _fft_info() -> str:
    major = int(np.__version__.split(".")[0])
    return "numpy.fft, pocketfft " + ("C (NumPy 1.x)" if major < 2 else "C++ (NumPy 2.x)")


def package_version(mod: str) -> str:
    """The installed version of module ``mod`` (its ``__version__``, else its distribution's
    metadata), "installed" when neither says, "not installed" when it does not import."""
    try:
        m = __import__(mod)
    except ImportError:
        return "not installed"
    if hasattr(m, "__version__"):
        return str(m.__version__)
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(mod)
    except PackageNotFoundError:
        return "installed"


def machine_info() -> dict:
    """Facts about this machine and the numeric stack, as a JSON-serialisable dict."""
    return {
        "cpu": _cpu_model(),
        "cores_usable": _usable_cores(),
        "cores_total": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": package_version("scipy"),
        "zfpy": package_version("zfpy"),
        "matplotlib": package_version("matplotlib"),
        "blas": _blas_info(),
        "simd": _simd_info(),
        "fft": _fft_info(),
        "threadpools": _threadpools(),
        "env_threads": {
            k: os.environ[k]
            for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
            if k in os.environ
        },
    }


def git_state() -> str:
    """Commit of the checkout and whether core/ has uncommitted changes (read-only git calls)."""
    import subprocess

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=ROOT, text=True, capture_output=True, timeout=10
        ).stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--", "core")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    if not head:
        return "unknown"
    return head + (" + uncommitted changes in core/" if dirty else "")


def machine_md(info: dict) -> str:
    """The machine dict as a markdown bullet list."""
    fft = info["fft"]
    lines = [
        f"- CPU: {info['cpu']}, {info['cores_usable']} usable core(s) "
        f"of {info['cores_total']}; {info['platform']}",
        f"- Python {info['python']}, NumPy {info['numpy']}, SciPy {info['scipy']}, "
        f"zfpy {info['zfpy']}, matplotlib {info['matplotlib']}",
        f"- BLAS: {info['blas']}; FFT: {fft}; SIMD (top): {info['simd']}",
        f"- thread pools: {info['threadpools']}"
        + (f"; env {info['env_threads']}" if info.get("env_threads") else ""),
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- timing


def interleaved(fns: dict, reps: int, warmup: int = 1) -> dict:
    """Median wall time of each callable, the runs of all of them interleaved.

    On a shared machine, load changes over a run; alternating the candidates (ABCABC...)
    makes their ratios far more stable than timing each in its own block.
    Returns ``{name: (median seconds, [times])}``.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {k: [] for k in fns}
    for _ in range(max(1, reps)):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return {k: (float(statistics.median(v)), v) for k, v in times.items()}


def median_time(fn: Callable[[], object], repeat: int = 3, warmup: int = 1) -> tuple[float, list]:
    """Median wall time (s) of ``repeat`` calls of ``fn`` after ``warmup`` untimed calls.

    Returns ``(median, all_times)``.
    """
    for _ in range(max(0, warmup)):
        fn()
    times = []
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


# --------------------------------------------------------------------------- tables


def fmt(x: object, digits: int = 2) -> str:
    """Cell text: floats with ``digits`` decimals, None as an em dash, the rest as str."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, float | np.floating):
        if not math.isfinite(float(x)):
            return "inf" if float(x) > 0 else ("-inf" if float(x) < 0 else "nan")
        return f"{float(x):.{digits}f}"
    return str(x)


def md_table(headers: Sequence[str], rows: Sequence[Sequence[object]], digits: int = 2) -> str:
    """A GitHub-markdown table; numeric columns are right-aligned."""
    cells = [[c if isinstance(c, str) else fmt(c, digits) for c in r] for r in rows]
    numeric = [
        all(not isinstance(r[i], str) or r[i] in ("—", "") for r in rows) if rows else False
        for i in range(len(headers))
    ]
    out = ["| " + " | ".join(headers) + " |"]
    out.append("|" + "|".join("---:" if num else "---" for num in numeric) + "|")
    out.extend("| " + " | ".join(r) + " |" for r in cells)
    return "\n".join(out)


def geomean(values: Sequence[float]) -> float | None:
    """Geometric mean of positive finite values (None when there are none)."""
    v = [float(x) for x in values if x is not None and math.isfinite(float(x)) and float(x) > 0]
    if not v:
        return None
    return float(math.exp(sum(math.log(x) for x in v) / len(v)))


# --------------------------------------------------------------------------- results


def results_dir(path: str | os.PathLike) -> Path:
    """Create (if needed) and return the output folder."""
    p = Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


def _jsonable(x: object) -> object:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating | float):
        f = float(x)
        return f if math.isfinite(f) else None
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def write_json(path: str | os.PathLike, data: dict) -> None:
    """Write ``data`` as indented JSON (non-finite floats become null)."""
    Path(path).write_text(json.dumps(_jsonable(data), indent=1, sort_keys=False) + "\n")


def read_json(path: str | os.PathLike) -> dict:
    """Read a JSON file written by :func:`write_json` ({} when missing or unreadable)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return {}


# --------------------------------------------------------------------------- data


def shared_data_root() -> Path:
    """The sample data folder: ``$CVR_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get(SHARED_DATA_ENV)
    if env:
        return Path(env).expanduser()
    return ROOT.parent / "shared" / "data"


def load_shared(name: str) -> np.ndarray | None:
    """``<root>/<name>/<name>.npy`` in its stored dtype, or None when absent."""
    p = shared_data_root() / name / f"{name}.npy"
    if not p.is_file():
        return None
    return np.load(p)


