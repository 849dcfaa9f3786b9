"""Outputs never destroy what they should not: devices, FIFOs, inputs, old files.

Every output of ``cvr encode|decode|render`` goes through :mod:`core.files.atomic`, which
replaces only a regular file, follows a symbolic link to the file it names, turns a
failed write (no space, file too large) into one error line with the old file intact,
and removes orphaned temporaries of earlier, killed writers.  The commands check all
their outputs before any work.  The CLI runs in a bounded child process
(:mod:`bounded_run`) except where a failure is simulated inside the process.
"""

from __future__ import annotations

import errno
import os
import resource
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bounded_run import assert_one_line_error, run_cli

from core import codec
from core.cli.commands import main
from core.errors import AtomicWriteError, CvrError, CvrSettingsError
from core.files import atomic
from core.files import guards as safe_files
from core.files.atomic import STALE_SECONDS, atomic_batch, atomic_write
from core.files.guards import output_target, output_targets
from core.format import cvrfile
from core.volume import as_volume

posix_only = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs POSIX FIFOs")
CLI_TIMEOUT = 60.0  # a CLI that opened a FIFO for writing would block: the bound fails it


def _volume() -> np.ndarray:
    return np.random.default_rng(0).random((16, 16, 16), dtype=np.float32)


@pytest.fixture
def work(tmp_path: Path) -> Path:
    """A folder with ``good.npy`` and its ``good.cvr``."""
    np.save(tmp_path / "good.npy", _volume())
    cvrfile.write(tmp_path / "good.cvr", codec.encode(as_volume(_volume())))
    return tmp_path


def _snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry of ``folder``: a regular file's bytes, or what else it is."""
    out: dict[str, bytes | str] = {}
    for p in folder.iterdir():
        st = p.lstat()
        if stat.S_ISLNK(st.st_mode):
            out[p.name] = f"link -> {os.readlink(p)}"
        elif stat.S_ISREG(st.st_mode):
            out[p.name] = p.read_bytes()
        else:
            out[p.name] = f"mode {stat.S_IFMT(st.st_mode):o}"
    return out


def _hidden_temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _dead_pid() -> int:
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    pid = int(proc.stdout)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return pid
    pytest.skip("the id of a finished process was reused at once")


# -- what an output path may name ----------------------------------------------------------


def test_a_device_is_refused_by_stat_alone():
    """``output_target`` only stats: safe to point at a real device."""
    if not os.path.exists(os.devnull) or not stat.S_ISCHR(os.stat(os.devnull).st_mode):
        pytest.skip("no character device at os.devnull")
    with pytest.raises(CvrSettingsError, match="is a device"):
        output_target(os.devnull)
    with pytest.raises(CvrSettingsError, match="is a device"):
        output_targets(["ok.cvr", os.devnull])
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


@posix_only
def test_fifo_socket_and_folder_are_refused_by_the_functions(tmp_path):
    fifo = tmp_path / "f.cvr"
    os.mkfifo(fifo)
    with pytest.raises(CvrSettingsError, match="FIFO"):
        output_target(fifo)
    with pytest.raises(CvrSettingsError, match="folder"):
        output_target(tmp_path)
    with pytest.raises(CvrSettingsError, match="FIFO"):
        atomic_write(fifo, lambda f: f.write(b"x"))
    assert stat.S_ISFIFO(fifo.lstat().st_mode)
    assert _hidden_temps(tmp_path) == []
    sock_path = tmp_path / "s.cvr"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        try:
            sock.bind(str(sock_path))
        except OSError:
            pytest.skip("cannot bind a Unix socket in the test folder")
        with pytest.raises(CvrSettingsError, match="socket"):
            atomic_write(sock_path, lambda f: f.write(b"x"))
        assert stat.S_ISSOCK(sock_path.lstat().st_mode)
    finally:
        sock.close()


@posix_only
@pytest.mark.parametrize(
    "args, fifo_name",
    [
        (["encode", "good.npy", "-o", "out.cvr"], "out.cvr"),
        (["decode", "good.cvr", "-o", "out.npy"], "out.npy"),
        (["render", "good.cvr", "-o", "out.exr"], "out.exr"),
        (["render", "good.cvr", "-o", "out.exr", "--preview", "out.png"], "out.png"),
    ],
)
def test_cli_refuses_a_fifo_output_and_leaves_it_a_fifo(work, args, fifo_name):
    os.mkfifo(work / fifo_name)
    link = "via-link" + Path(fifo_name).suffix
    os.symlink(fifo_name, work / link)
    res = run_cli(args, cwd=work, timeout=CLI_TIMEOUT)
    assert_one_line_error(res, fifo_name, "FIFO")
    assert stat.S_ISFIFO((work / fifo_name).lstat().st_mode)
    assert not (work / "out.exr").exists() or fifo_name == "out.exr"  # refused before work
    linked = [(link if a == fifo_name else a) for a in args]
    res = run_cli(linked, cwd=work, timeout=CLI_TIMEOUT)
    assert_one_line_error(res, link, "FIFO")
    assert stat.S_ISFIFO((work / fifo_name).lstat().st_mode)
    assert _hidden_temps(work) == []


@posix_only
def test_a_fifo_appearing_during_the_write_is_not_replaced(tmp_path):
    """The destination is checked again right before the rename."""
    dest = tmp_path / "out.cvr"
    dest.write_bytes(b"old")

    def swap_in_fifo(fh):
        fh.write(b"new content")
        dest.unlink()
        os.mkfifo(dest)

    with pytest.raises(AtomicWriteError, match="became a FIFO"):
        atomic_write(dest, swap_in_fifo)
    assert stat.S_ISFIFO(dest.lstat().st_mode)
    assert _hidden_temps(tmp_path) == []


def test_a_link_appearing_during_the_write_is_not_replaced(tmp_path):
    dest, other = tmp_path / "out.cvr", tmp_path / "other"
    dest.write_bytes(b"old")
    other.write_bytes(b"other")

    def swap_in_link(fh):
        fh.write(b"new content")
        dest.unlink()
        os.symlink(other, dest)

    with pytest.raises(AtomicWriteError, match="became a symbolic link"):
        atomic_write(dest, swap_in_link)
    assert dest.is_symlink() and other.read_bytes() == b"other"
    assert _hidden_temps(tmp_path) == []


# -- outputs over inputs and over each other -----------------------------------------------


@pytest.mark.parametrize("alias", ["same", "symlink", "hardlink"])
def test_encode_over_its_input_is_refused(work, alias):
    before = _snapshot(work)
    out = "good.npy"
    if alias == "symlink":
        os.symlink("good.npy", work / "alias.npy")
        out = "alias.npy"
    elif alias == "hardlink":
        os.link(work / "good.npy", work / "alias.npy")
        out = "alias.npy"
    res = run_cli(["encode", "good.npy", "-o", out], cwd=work)
    assert_one_line_error(res, out, "is the input", "destroy")
    assert (work / "good.npy").read_bytes() == before["good.npy"]
    assert _hidden_temps(work) == []


def test_decode_over_its_input_is_refused(work):
    """Named .npy so that only the input check can refuse it."""
    (work / "g.npy").write_bytes((work / "good.cvr").read_bytes())
    before = (work / "g.npy").read_bytes()
    res = run_cli(["decode", "g.npy", "-o", "g.npy"], cwd=work)
    assert_one_line_error(res, "g.npy", "is the input")
    assert (work / "g.npy").read_bytes() == before
    res = run_cli(["decode", "good.cvr", "-o", "good.cvr"], cwd=work)
    assert_one_line_error(res, ".npy")


@pytest.mark.parametrize(
    "args, victim",
    [
        (["render", "good.cvr", "-o", "good.cvr"], "good.cvr"),
        (["render", "good.cvr", "-o", "d.exr", "--preview", "good.cvr"], "good.cvr"),
        (["render", "good.cvr", "--tf", "table", "--table", "t.csv", "-o", "t.csv"], "t.csv"),
    ],
)
def test_render_over_an_input_is_refused(work, args, victim):
    (work / "t.csv").write_text("not even a table\n")
    before = _snapshot(work)
    res = run_cli(args, cwd=work)
    assert_one_line_error(res, victim, "is the input")
    assert _snapshot(work) == before


def test_render_with_one_file_for_both_outputs_is_refused_before_reading(work):
    """The input does not even exist: the output check comes first, before any render."""
    for out, preview in [("d.exr", "d.exr"), ("d.exr", "./d.exr")]:
        res = run_cli(["render", "missing.cvr", "-o", out, "--preview", preview], cwd=work)
        assert_one_line_error(res, "two outputs name the same file")
    (work / "d.exr").write_bytes(b"old exr")
    os.symlink("d.exr", work / "d.png")
    before = _snapshot(work)
    res = run_cli(["render", "good.cvr", "-o", "d.exr", "--preview", "d.png"], cwd=work)
    assert_one_line_error(res, "two outputs name the same file")
    assert _snapshot(work) == before


@pytest.mark.parametrize(
    "preview, fragment",
    [("nowhere/p.png", "does not exist"), (".", "is a folder")],
)
def test_a_bad_second_output_costs_no_render(work, preview, fragment):
    res = run_cli(["render", "missing.cvr", "-o", "d.exr", "--preview", preview], cwd=work)
    assert_one_line_error(res, fragment)  # not "not found": nothing was read
    res = run_cli(["render", "good.cvr", "-o", "d.exr", "--preview", preview], cwd=work)
    assert_one_line_error(res, fragment)
    assert not (work / "d.exr").exists()


def test_an_unwritable_folder_is_refused_up_front(tmp_path, monkeypatch):
    """(Root may write anywhere, so ``os.access`` stands in for a read-only folder.)"""
    monkeypatch.setattr(safe_files.os, "access", lambda path, mode: False)
    with pytest.raises(CvrSettingsError, match="not writable"):
        output_targets([tmp_path / "out.cvr"])


# -- symbolic links are followed -----------------------------------------------------------


def test_a_symlinked_output_replaces_the_target_and_keeps_the_link(work):
    real = work / "store"
    real.mkdir()
    (real / "vol.cvr").write_bytes(b"old")
    os.symlink(real / "vol.cvr", work / "link.cvr")
    os.symlink(real / "new.exr", work / "dangling.exr")  # a link to a file not there yet
    res = run_cli(["encode", "good.npy", "-o", "link.cvr"], cwd=work)
    assert res.returncode == 0, res.stderr
    assert os.readlink(work / "link.cvr") == str(real / "vol.cvr")
    assert cvrfile.read(real / "vol.cvr").shape == (16, 16, 16)
    res = run_cli(["render", "good.cvr", "-o", "dangling.exr"], cwd=work)
    assert res.returncode == 0, res.stderr
    assert (work / "dangling.exr").is_symlink() and (real / "new.exr").stat().st_size > 0
    assert _hidden_temps(work) == [] and _hidden_temps(real) == []


# -- failed writes: one line, old file intact, no temporary left ---------------------------


def test_no_space_left_during_the_write(tmp_path):
    dest = tmp_path / "out.cvr"
    dest.write_bytes(b"original")

    def full_disk(fh):
        fh.write(b"the first part of the new conte")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(AtomicWriteError) as info:
        atomic_write(dest, full_disk)
    err = info.value
    assert isinstance(err, CvrSettingsError) and isinstance(err, CvrError)
    assert isinstance(err, OSError)  # callers that catch OSError still see it
    assert str(err) == f"cannot write {dest}: No space left on device"
    assert dest.read_bytes() == b"original"
    assert os.listdir(tmp_path) == ["out.cvr"]


@pytest.mark.parametrize("command", ["encode", "decode", "render"])
def test_no_space_left_through_the_cli(work, command, monkeypatch, capsys):
    """ENOSPC at fsync (where a full network disk may first say so), in-process."""
    out = {"encode": "out.cvr", "decode": "out.npy", "render": "out.exr"}[command]
    src = "good.npy" if command == "encode" else "good.cvr"
    args = [command, str(work / src), "-o", str(work / out)]
    if command == "render":
        args += ["--preview", str(work / "out.png")]
        (work / "out.png").write_bytes(b"old png")
    (work / out).write_bytes(b"old output")
    before = _snapshot(work)

    def no_space(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "fsync", no_space)
    assert main(args) == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines == [f"cvr: error: cannot write {work / out}: No space left on device"]
    assert _snapshot(work) == before


def _limit_file_size(nbytes: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))

    return apply


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="needs RLIMIT_FSIZE and SIGXFSZ")
@pytest.mark.parametrize(
    "args, outputs",
    [
        (["encode", "good.npy", "-o", "out.cvr"], ["out.cvr"]),
        (["decode", "good.cvr", "-o", "out.npy"], ["out.npy"]),
        (["render", "good.cvr", "-o", "out.exr", "--preview", "out.png"], ["out.exr", "out.png"]),
    ],
)
def test_file_size_limit_for_real(work, monkeypatch, args, outputs):
    """RLIMIT_FSIZE of 1 KiB: EFBIG (the CLI ignores SIGXFSZ), one line, old files intact."""
    monkeypatch.setenv("PYTHONDONTWRITEBYTECODE", "1")  # no .pyc write may hit the limit
    for name in outputs:
        (work / name).write_bytes(b"old " + name.encode())
    before = _snapshot(work)
    res = run_cli(args, cwd=work, extra_limits=_limit_file_size(1024))
    assert_one_line_error(res, f"cannot write {outputs[0]}", os.strerror(errno.EFBIG))
    assert _snapshot(work) == before


def test_a_failed_companion_leaves_both_old_files(tmp_path):
    main_f, preview = tmp_path / "d.exr", tmp_path / "d.png"
    main_f.write_bytes(b"old exr")
    preview.write_bytes(b"old png")

    def no_space(fh):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(AtomicWriteError, match="cannot write .*d.png: No space"):
        with atomic_batch():
            atomic_write(main_f, lambda f: f.write(b"new exr"))
            atomic_write(preview, no_space)
    assert main_f.read_bytes() == b"old exr" and preview.read_bytes() == b"old png"
    assert _hidden_temps(tmp_path) == []


def test_a_batch_renames_only_at_its_end(tmp_path):
    main_f, preview = tmp_path / "d.exr", tmp_path / "d.png"
    main_f.write_bytes(b"old exr")
    preview.write_bytes(b"old png")
    with atomic_batch():
        atomic_write(main_f, lambda f: f.write(b"new exr"))
        atomic_write(preview, lambda f: f.write(b"new png"))
        assert main_f.read_bytes() == b"old exr" and preview.read_bytes() == b"old png"
        assert len(_hidden_temps(tmp_path)) == 2
    assert main_f.read_bytes() == b"new exr" and preview.read_bytes() == b"new png"
    with pytest.raises(RuntimeError, match="stop"), atomic_batch():
        atomic_write(main_f, lambda f: f.write(b"newer exr"))
        raise RuntimeError("stop")
    assert main_f.read_bytes() == b"new exr" and _hidden_temps(tmp_path) == []
    with pytest.raises(CvrSettingsError, match="two outputs"), atomic_batch():
        atomic_write(main_f, lambda f: f.write(b"a"))
        atomic_write(main_f, lambda f: f.write(b"b"))
    assert main_f.read_bytes() == b"new exr" and _hidden_temps(tmp_path) == []


def test_a_failed_main_rename_never_leaves_the_old_companion(tmp_path, monkeypatch):
    """The old preview goes before the EXR is renamed: new EXR with no PNG, not an old one."""
    main_f, preview = tmp_path / "d.exr", tmp_path / "d.png"
    main_f.write_bytes(b"old exr")
    preview.write_bytes(b"old png")
    real = os.replace
    calls = []

    def second_fails(src, dst):
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", second_fails)
    with pytest.raises(AtomicWriteError, match="cannot replace .*d.png: Input/output error"):
        with atomic_batch():
            atomic_write(main_f, lambda f: f.write(b"new exr"))
            atomic_write(preview, lambda f: f.write(b"new png"))
    assert main_f.read_bytes() == b"new exr" and not preview.exists()
    assert _hidden_temps(tmp_path) == []


# -- messages stay one line ----------------------------------------------------------------


def test_a_newline_in_an_output_name_stays_escaped(work):
    res = run_cli(["encode", "good.npy", "-o", "no\nfolder/out.cvr"], cwd=work)
    line = assert_one_line_error(res, "does not exist")
    assert "no\\nfolder" in line
    if hasattr(os, "mkfifo"):
        os.mkfifo(work / "pipe\nname.cvr")
        res = run_cli(["encode", "good.npy", "-o", "pipe\nname.cvr"], cwd=work)
        assert "pipe\\nname.cvr" in assert_one_line_error(res, "FIFO")
    res = run_cli(["encode", "good.npy", "-o", "two\nlines.cvr"], cwd=work)
    assert res.returncode == 0 and res.stdout.count("\n") == 1, res.stdout
    assert (work / "two\nlines.cvr").is_file()


def test_main_restores_the_callers_sigxfsz_handler(work):
    sig = getattr(signal, "SIGXFSZ", None)
    if sig is None:
        pytest.skip("no SIGXFSZ")
    before = signal.getsignal(sig)
    assert main(["decode", str(work / "good.cvr"), "-o", str(work / "out.npy")]) == 0
    assert signal.getsignal(sig) == before


# -- orphaned temporaries ------------------------------------------------------------------


def test_stale_temporaries_of_the_same_name_are_removed(work):
    dead, live = _dead_pid(), os.getpid()
    old = time.time() - 2 * STALE_SECONDS
    (work / "out.cvr").write_bytes(b"old")
    (work / "precious").write_bytes(b"keep me")
    gone = {
        f".out.cvr.{dead}.abcd.tmp": None,
        f".out.cvr.{dead}.k2j4h7x1.tmp": None,
        f".out.cvr.{live}.zzzz9999.tmp": old,  # a live pid, untouched for two hours
        ".out.cvr.q8w7e6r5.tmp": old,  # a name without a pid, judged by its age: old
    }
    kept = {
        f".out.cvr.{live}.abcd1234.tmp": None,  # a writer at work
        ".out.cvr.q8w7e6r4.tmp": None,  # a name without a pid, recent
        f".other.cvr.{dead}.abcd1234.tmp": None,  # another destination's
        f"out.cvr.{dead}.abcd1234.tmp": None,  # not hidden: not ours
        f".out.cvr.{dead}.abcd1234.tmp.bak": None,
        f".out.cvr.{dead}.ABCD1234.tmp": None,
        f".out.cvr.x{dead}.abcd1234.tmp": None,
    }
    for name, mtime in {**gone, **kept}.items():
        (work / name).write_bytes(b"partial")
        if mtime is not None:
            os.utime(work / name, (mtime, mtime))
    (work / f".out.cvr.{dead}.dir00000.tmp").mkdir()  # not a regular file
    os.symlink(work / "precious", work / f".out.cvr.{dead}.link0000.tmp")
    res = run_cli(["encode", "good.npy", "-o", "out.cvr"], cwd=work)
    assert res.returncode == 0, res.stderr
    names = set(os.listdir(work))
    assert not names & set(gone), names & set(gone)
    assert set(kept) <= names
    assert (work / f".out.cvr.{dead}.dir00000.tmp").is_dir()
    assert (work / f".out.cvr.{dead}.link0000.tmp").is_symlink()
    assert (work / "precious").read_bytes() == b"keep me"
    assert cvrfile.read(work / "out.cvr").shape == (16, 16, 16)


def test_temporaries_carry_the_writers_pid_and_fit_long_names(tmp_path):
    seen = []
    long_name = "v" * 240 + ".cvr"  # the temporary of the full name would exceed NAME_MAX

    def look(fh):
        seen.extend(_hidden_temps(tmp_path))
        fh.write(b"x")

    atomic_write(tmp_path / "a.cvr", look)
    assert len(seen) == 1 and seen[0].startswith(f".a.cvr.{os.getpid()}.")
    dead = _dead_pid()
    orphan = tmp_path / f".{long_name[:50]}.{dead}.abcd1234.tmp"
    orphan.write_bytes(b"partial")
    atomic_write(tmp_path / long_name, lambda f: f.write(b"long"))
    assert (tmp_path / long_name).read_bytes() == b"long" and not orphan.exists()
    assert _hidden_temps(tmp_path) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_full_stdout_is_one_line(work: Path):
    """``info`` printing to a full disk (/dev/full) reports it once, in one line."""
    from bounded_run import ROOT

    with open("/dev/full", "w") as full:
        proc = subprocess.run(
            [sys.executable, "-m", "core", "info", "good.cvr"],
            cwd=work,
            env=dict(os.environ, PYTHONPATH=str(ROOT)),
            stdout=full,
            stderr=subprocess.PIPE,
            text=True,
            timeout=60,
        )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.splitlines() == ["cvr: error: No space left on device"], proc.stderr
