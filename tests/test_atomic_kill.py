"""Nothing lost: a writer killed with SIGKILL mid-write never damages the file it replaces.

``core.files.atomic.atomic_write`` (used by ``cvrfile.write``, ``exr.write_exr``, PNG previews
and ``cvr decode``) writes a temporary file ``.<name>.<pid>.<random>.tmp`` in the
destination folder, fsyncs it and renames it over the destination.  A process killed
before the rename cannot run any clean-up: the previous file must stay byte-identical,
nothing partial may appear under the final name, and the orphaned temporary file keeps
its own hidden name, which no reader mistakes for a volume, a ``.cvr`` or a TIFF slice.
The next write of the same name removes it, since the pid it carries is gone.

``cvr render -o X.exr --preview X.png`` writes both files as one
:func:`core.files.atomic.atomic_batch`: killed at any point it leaves the old pair, the old
EXR without a preview, the new EXR without a preview or the new pair, never a new EXR
beside the old PNG.

Each test runs the writer in a child interpreter:

* deterministic: the child's file object is wrapped so that it writes 4 KiB pieces and
  crawls after the first ones, announcing the temporary file; the parent kills it then;
* timing-based: real, unslowed writes of a large file (and the ``cvr encode`` command)
  killed after random delays; whatever the moment, the destination holds either the old
  bytes or the complete new file.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from core import codec
from core.errors import CvrInputError
from core.format import cvrfile
from core.io import formats as io_formats
from core.volume import as_volume

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not hasattr(signal, "SIGKILL"), reason="needs POSIX signals (SIGKILL)"
)

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from core.files import atomic
    from core import codec
    from core.format import cvrfile
    from core.image import exr
    from core.volume import as_volume

    kind, dest, ready = sys.argv[1], sys.argv[2], sys.argv[3]
    real = atomic.atomic_write

    class Crawl:
        # writes in 4 KiB pieces; after 8 KiB it says so (ready file), then crawls
        def __init__(self, fh):
            self.fh, self.done, self.told = fh, 0, False
        def write(self, b):
            mv = memoryview(b).cast("B")
            for i in range(0, len(mv), 4096):
                self.fh.write(mv[i : i + 4096])
                self.fh.flush()
                self.done += len(mv[i : i + 4096])
                if self.done >= 8192 and not self.told:
                    with open(ready, "w") as f:
                        f.write("writing")
                    self.told = True
                if self.told:
                    time.sleep(0.05)
            return len(mv)
        def __getattr__(self, name):
            return getattr(self.fh, name)

    def crawling_atomic_write(path, fn):
        return real(path, lambda fh: fn(Crawl(fh)))

    if kind == "cvr":
        cvrfile.atomic_write = crawling_atomic_write
        a = np.random.default_rng(1).normal(size=(32, 32, 32)).astype(np.float32)
        cv = codec.encode(as_volume(a), codec.EncodeSettings(block=4, psnr=60))
        cvrfile.write(dest, cv)
    elif kind == "exr":
        exr.atomic_write = crawling_atomic_write
        rgba = np.random.default_rng(2).random((256, 256, 4)).astype(np.float32)
        exr.write_exr(dest, rgba, depth=rgba[..., 0] * 10)
    elif kind == "big":  # unslowed: many MiB through the real atomic_write
        block = np.random.default_rng(3).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
        n = int(sys.argv[4])
        def fill(fh):
            with open(ready, "w") as f:
                f.write("started")
            for i in range(n):
                fh.write(block)
        real(dest, fill)
    print("finished", flush=True)
    """
)


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return env


def _spawn(kind: str, dest: Path, ready: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, kind, str(dest), str(ready), *extra],
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"writer ended before it started writing: {err.decode()[-2000:]}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("writer did not start writing in time")
        time.sleep(0.005)


def _kill(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    return proc.returncode


def _leftovers(folder: Path, dest: Path) -> list[Path]:
    """Files in the destination folder other than the destination itself."""
    return sorted(p for p in folder.iterdir() if p.name != dest.name)


def _temp_pattern(dest: Path) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(dest.name)}\..+\.tmp$")


def _old_cvr() -> bytes:
    a = np.zeros((6, 7, 8), np.float32)
    a[2:4, 3:5, 1:6] = 5.0
    return cvrfile.to_bytes(codec.encode(as_volume(a), codec.EncodeSettings(block=4)))


@pytest.mark.parametrize("kind, name", [("cvr", "volume.cvr"), ("exr", "image.exr")])
def test_sigkill_mid_write_keeps_the_previous_file(tmp_path, kind, name):
    if kind == "exr":
        pytest.importorskip("OpenEXR")
    folder = tmp_path / "out"
    folder.mkdir()
    dest = folder / name
    old = _old_cvr() if kind == "cvr" else b"previous image bytes " * 100
    dest.write_bytes(old)
    ready = tmp_path / "ready"
    proc = _spawn(kind, dest, ready)
    try:
        _wait_for(ready, proc)
        temps = _leftovers(folder, dest)
        assert len(temps) == 1 and _temp_pattern(dest).match(temps[0].name), temps
        assert temps[0].name.startswith(f".{name}.{proc.pid}."), temps  # the writer's pid
        temp = temps[0]
        assert temp.stat().st_size >= 8192  # the new data are on their way
        assert dest.read_bytes() == old
    finally:
        code = _kill(proc)
    assert code == -signal.SIGKILL
    assert dest.read_bytes() == old, "the previous file was damaged"
    left = _leftovers(folder, dest)
    assert left == [temp], left  # only the orphaned temporary file, under its own name
    assert temp.stat().st_size < 4096 * 40  # it really was cut off mid-write
    if kind == "cvr":
        # readers are not fooled by the orphan and the old file still reads
        cv = cvrfile.read(dest)
        assert cv.shape == (6, 7, 8)
        with pytest.raises(CvrInputError, match="unknown volume file type"):
            io_formats.read(temp)
        assert sorted(folder.glob("*.cvr")) == [dest]  # hidden: globs skip it
        # a later write replaces the file and removes the dead writer's orphan
        cvrfile.write(dest, cvrfile.from_bytes(old))
        assert dest.read_bytes() == old and not temp.exists()
        assert _leftovers(folder, dest) == []


def test_orphaned_temp_files_are_ignored_by_a_tiff_stack(tmp_path):
    """A stack directory holding an orphan of an interrupted slice write reads as before."""
    tifffile = pytest.importorskip("tifffile")
    stack = tmp_path / "stack"
    stack.mkdir()
    for i in range(3):
        tifffile.imwrite(str(stack / f"s{i}.tif"), np.full((4, 5), i, np.uint8))
    (stack / ".s3.tif.k2j4h.tmp").write_bytes(b"II*\0 partial")
    (stack / ".s1.tif.abcd.tmp").write_bytes(b"")
    v = io_formats.read(stack)
    assert v.shape == (3, 4, 5) and v.meta["files"] == 3


def test_random_kills_of_a_large_write_leave_old_or_new(tmp_path):
    """Unslowed 32 MiB writes (with fsync) killed at random moments: old or new, never part."""
    folder = tmp_path / "out"
    folder.mkdir()
    dest = folder / "big.bin"
    old = b"old" * 1000
    dest.write_bytes(old)
    rng = random.Random(7)
    delays = [0.0, 0.002, rng.uniform(0.0, 0.05), rng.uniform(0.0, 0.2)]
    outcomes = []
    for trial in range(8):
        if trial >= len(delays) and "old" in outcomes:
            break
        ready = tmp_path / f"ready{trial}"
        proc = _spawn("big", dest, ready, "32")
        try:
            _wait_for(ready, proc)
            time.sleep(delays[trial] if trial < len(delays) else 0.0)
        finally:
            _kill(proc)
        got = dest.read_bytes()
        assert got == old or len(got) == 32 << 20, len(got)
        outcomes.append("new" if got != old else "old")
        if got != old:
            dest.write_bytes(old)
        for p in _leftovers(folder, dest):
            assert _temp_pattern(dest).match(p.name), p.name
            p.unlink()
    assert "old" in outcomes  # at least one kill landed mid-write


def test_killing_cvr_encode_never_leaves_a_partial_file(tmp_path):
    """The real command line, killed while it works (any stage): old file or complete new."""
    a = np.random.default_rng(4).normal(size=(48, 48, 48)).astype(np.float32)
    src = tmp_path / "a.npy"
    np.save(src, a)
    dest = tmp_path / "a.cvr"
    old = _old_cvr()
    for delay in (0.05, 0.4, 30.0):
        dest.write_bytes(old)
        proc = subprocess.Popen(
            [sys.executable, "-m", "core", "encode", str(src), "-o", str(dest), "--block", "8"],
            cwd=ROOT,
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < delay:
            if any(_temp_pattern(dest).match(p.name) for p in tmp_path.iterdir()):
                break  # the write has begun: kill it now
            time.sleep(0.002)
        finished = proc.poll() is not None
        _kill(proc)
        got = dest.read_bytes()
        if got == old:
            cvrfile.read(dest)
        else:  # the rename happened: it must be the complete new file
            cv = cvrfile.read(dest)
            assert cv.shape == a.shape and codec.psnr(a, codec.decode(cv)) >= 45 - 1e-6
        if finished:
            assert got != old
        for p in tmp_path.iterdir():
            if p.name not in ("a.npy", "a.cvr"):
                assert _temp_pattern(dest).match(p.name), p.name


RENDER_CHILD = textwrap.dedent(
    """
    import os, signal, sys
    from core.cli import commands as cli
    from core.image import png

    point = sys.argv[1]
    real_replace, renames = os.replace, []

    def replace(src, dst):  # dies right before the n-th rename of the batch
        renames.append(dst)
        if point == f"rename{len(renames)}":
            os.kill(os.getpid(), signal.SIGKILL)
        return real_replace(src, dst)

    os.replace = replace
    if point == "staging":  # dies while the PNG's temporary is half written
        real_write = png.atomic_write
        def dying(path, fn, **kw):
            def half(fh):
                fh.write(b"half a png")
                fh.flush()
                os.kill(os.getpid(), signal.SIGKILL)
            return real_write(path, half, **kw)
        png.atomic_write = dying
    sys.exit(cli.main(sys.argv[2:]))
    """
)


@pytest.mark.parametrize(
    "point, exr_state, png_state",
    [("staging", "old", "old"), ("rename1", "old", "missing"), ("rename2", "new", "missing")],
)
def test_a_killed_render_never_leaves_a_new_exr_beside_an_old_preview(
    tmp_path, point, exr_state, png_state
):
    exr = pytest.importorskip("core.image.exr")
    pytest.importorskip("OpenEXR")
    cvrfile.write(tmp_path / "v.cvr", cvrfile.from_bytes(_old_cvr()))
    out, preview = tmp_path / "v.exr", tmp_path / "v.png"
    out.write_bytes(b"old exr")
    preview.write_bytes(b"old png")
    args = ["render", str(tmp_path / "v.cvr"), "-o", str(out), "--preview", str(preview)]
    proc = subprocess.run(
        [sys.executable, "-c", RENDER_CHILD, point, *args],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]

    def state(path: Path, old: bytes) -> str:
        if not path.exists():
            return "missing"
        return "old" if path.read_bytes() == old else "new"

    assert (state(out, b"old exr"), state(preview, b"old png")) == (exr_state, png_state)
    if exr_state == "new":
        channels, _ = exr.read_exr(out)
        assert set("RGBA") <= set(channels)
    # the next render completes the pair and removes the killed writer's temporaries
    done = subprocess.run(
        [sys.executable, "-m", "core", *args], cwd=ROOT, env=_env(), capture_output=True
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    assert state(out, b"old exr") == "new" and state(preview, b"old png") == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.cvr", "v.exr", "v.png"]
