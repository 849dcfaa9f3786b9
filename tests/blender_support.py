"""Helpers shared by the Blender package tests and ``tests/blender_runner.py`` (no bpy here).

``bpy`` can be imported only once per process and writes into the user's
Blender configuration unless ``BLENDER_USER_RESOURCES`` points elsewhere before
it is imported, so every Blender check runs in a child process
(:func:`run_checks`) with that variable set to a fresh temporary folder.  The
child is ``tests/blender_runner.py`` on this Python (which must have the ``bpy``
module), or a Blender binary named by ``CVR_BLENDER``::

    CVR_BLENDER=/path/to/blender python -m pytest tests/test_blender_package.py
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "REPO_ROOT",
    "RUNNER",
    "RESULT_PREFIX",
    "CheckResult",
    "shared_data_dir",
    "headsq_path",
    "blender_command",
    "blender_unavailable_reason",
    "encode_result",
    "decode_results",
    "run_checks",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
RUNNER = Path(__file__).resolve().with_name("blender_runner.py")
RESULT_PREFIX = "CVR-CHECK "


@dataclass(frozen=True)
class CheckResult:
    """Outcome of one runner check: status is ``"pass"``, ``"fail"`` or ``"skip"``."""

    name: str
    status: str
    detail: str = ""
    seconds: float = 0.0


def shared_data_dir() -> Path:
    """The shared sample data: ``$CVR_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("CVR_SHARED_DATA")
    return Path(env).expanduser() if env else REPO_ROOT.parent / "shared" / "data"


def headsq_path() -> Path:
    """The quarter-resolution CT head (NRRD with a detached header)."""
    return shared_data_dir() / "headsq_ct" / "quarter.nhdr"


def blender_command() -> list[str]:
    """Command prefix that runs the runner: Blender binary (``CVR_BLENDER``) or this Python."""
    blender = os.environ.get("CVR_BLENDER")
    if blender:
        return [blender, "--background", "--factory-startup", "--python", str(RUNNER), "--"]
    return [sys.executable, str(RUNNER)]


def blender_unavailable_reason() -> str | None:
    """Why the Blender checks cannot run here, or None when they can."""
    blender = os.environ.get("CVR_BLENDER")
    if blender:
        return None if Path(blender).is_file() else f"CVR_BLENDER={blender} is not a file"
    try:
        if importlib.util.find_spec("bpy") is None:
            return (
                "the bpy module is not installed in this Python (pip install bpy, "
                "or set CVR_BLENDER to a Blender binary)"
            )
    except (ImportError, ValueError) as e:
        return f"bpy cannot be located: {e}"
    return None


def encode_result(result: CheckResult) -> str:
    """One output line for a result (what the runner prints, after a newline of its own)."""
    return RESULT_PREFIX + json.dumps(result.__dict__)


def decode_results(text: str) -> dict[str, CheckResult]:
    """Results printed by the runner, by check name (other output lines are ignored)."""
    out: dict[str, CheckResult] = {}
    for line in text.splitlines():
        # Blender's own messages may lack a final newline, so a result can start mid-line.
        at = line.find(RESULT_PREFIX)
        if at >= 0:
            r = CheckResult(**json.loads(line[at + len(RESULT_PREFIX) :]))
            out[r.name] = r
    return out


@dataclass(frozen=True)
class RunOutput:
    """Results of one runner process plus its exit status, output and wall time."""

    results: dict[str, CheckResult]
    returncode: int
    output: str
    seconds: float


def run_checks(names: list[str], zip_path: Path, timeout: float = 900.0) -> RunOutput:
    """Run runner checks ``names`` (in order) in one child process on package ``zip_path``.

    The child gets a fresh, deleted-afterwards ``BLENDER_USER_RESOURCES`` and a
    scratch folder; the repository is not put on its ``sys.path``, so the add-on
    under test is the installed package alone.
    """
    with tempfile.TemporaryDirectory(prefix="cvr-blender-") as tmp:
        env = dict(os.environ)
        env["BLENDER_USER_RESOURCES"] = str(Path(tmp, "user_resources"))
        env.pop("PYTHONPATH", None)
        cmd = [*blender_command(), "--zip", str(zip_path), "--scratch", str(Path(tmp, "scratch"))]
        cmd += names
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(
                cmd,
                cwd=tmp,
                env=env,
                capture_output=True,
                text=True,
                timeout=timeout,
                check=False,
            )
            output, rc = proc.stdout + proc.stderr, proc.returncode
        except subprocess.TimeoutExpired as e:
            parts = [
                p.decode(errors="replace") if isinstance(p, bytes) else (p or "")
                for p in (e.stdout, e.stderr)
            ]
            output, rc = f"timed out after {timeout} s\n" + "".join(parts), -1
        return RunOutput(decode_results(output), rc, output, time.perf_counter() - t0)


def assert_run_complete(run: RunOutput, order: list[str]) -> None:
    """Every check of ``order`` reported, and the child's exit status says whether any failed."""
    failed = [r.name for r in run.results.values() if r.status == "fail"]
    missing = [n for n in order if n not in run.results]
    assert not missing, f"no result for {missing} (crash?):\n{run.output[-4000:]}"
    assert (run.returncode == 0) == (not failed), run.output[-4000:]


def check_result(run: RunOutput, name: str) -> None:
    """One runner check as a pytest outcome: pass, skip (with its reason) or fail."""
    import pytest

    result = run.results.get(name)
    if result is None:
        pytest.fail(f"check {name} reported nothing:\n{run.output[-4000:]}")
    if result.status == "skip":
        pytest.skip(result.detail)
    assert result.status == "pass", result.detail
