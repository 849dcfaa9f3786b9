"""Run the CLI on hostile input in a child process bounded in time and memory.

``run_cli(args)`` starts ``python -m core ARGS`` with an address-space limit
(``RLIMIT_AS``) and a wall-clock timeout, and returns the exit status with what it
printed; :func:`assert_one_line_error` checks the CLI's contract for bad input: exit
status 2 and a single ``cvr: error:`` line on stderr, no traceback.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MEMORY_LIMIT = 1 << 31
"""Address space a hostile-input run may reserve (2 GiB: NumPy and SciPy alone map ~1 GiB)."""

TIME_LIMIT = 60.0
"""Seconds a hostile-input run may take before it counts as a hang."""


@dataclass(frozen=True)
class CliResult:
    returncode: int
    stdout: str
    stderr: str


def _limit(memory: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))

    return apply


def run_cli(
    args: list[str],
    cwd: str | os.PathLike | None = None,
    memory: int = MEMORY_LIMIT,
    timeout: float = TIME_LIMIT,
    extra_limits=None,
) -> CliResult:
    """``python -m core *args`` under ``memory`` bytes of address space and ``timeout`` s.

    ``extra_limits`` is an optional callable run in the child before exec (for example
    to set ``RLIMIT_FSIZE``).  A run past ``timeout`` fails the calling test.
    """
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENBLAS_NUM_THREADS="1")
    base = _limit(memory)

    def pre() -> None:
        base()
        if extra_limits is not None:
            extra_limits()

    try:
        proc = subprocess.run(
            [sys.executable, "-m", "core", *map(str, args)],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            preexec_fn=pre,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired:
        raise AssertionError(f"cvr {' '.join(map(str, args))} ran past {timeout} s") from None
    return CliResult(proc.returncode, proc.stdout, proc.stderr)


def assert_one_line_error(res: CliResult, *fragments: str) -> str:
    """Exit status 2, one ``cvr: error:`` line on stderr naming every fragment; returns it."""
    lines = res.stderr.splitlines()
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("cvr: error: "), res.stderr[-2000:]
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    return lines[0]
