"""The extension in a distribution-built Blender: Debian's ``blender`` package, with its UI.

Usage (as root, on Linux; the first run downloads about 600 MB of Debian packages)::

    python tests/distro_blender.py [--root DIR] [--out DIR] [--zip dist/cvr-0.1.0.zip]

Blender built by a Linux distribution links the system's libraries (OpenEXR, OpenImageIO,
Python) instead of the ones blender.org bundles, and Debian's package does not depend on
NumPy: what users of such a Blender meet is checked here, in a Debian trixie tree made
with ``debootstrap`` (kept in ``--root`` and reused) and entered with ``chroot`` inside a
private mount namespace (``unshare -m``), so nothing is left mounted when it ends:

1. every check of ``tests/blender_runner.py`` in ``blender --background``;
2. the interface steps of ``tests/blender_ui_session.py`` in Blender's window on Xvfb:
   the import job with a real Esc key, F12, the Render button, an animation, and
   screenshots of the panel and the viewport proxy (saved in ``--out``);
3. a second window session quit while the Render button's job runs: no traceback;
4. enabling the extension in that Blender with NumPy hidden: it must say how to
   install NumPy and register nothing.

Each check prints one ``CVR-CHECK`` line; the exit status is 1 when any failed, 2 when
the tree cannot be made here (not root, no ``debootstrap``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from blender_support import (  # noqa: E402
    REPO_ROOT,
    CheckResult,
    decode_results,
    encode_result,
    shared_data_dir,
)

SUITE = "trixie"
MIRROR = "http://deb.debian.org/debian"
PACKAGES = ("blender", "python3-numpy", "xvfb", "xauth", "x11-apps", "xdotool")
DEFAULT_ROOT = REPO_ROOT / ".cache" / f"debian-{SUITE}-blender"
#: Where the tree sees the checkout, the shared data and the output folder.
INSIDE_REPO, INSIDE_DATA, INSIDE_OUT = "/cvr", "/shared-data", "/out"
SCREEN = "-screen 0 1280x800x24"
NUMPY_DIR = "/usr/lib/python3/dist-packages/numpy"

# Mount what the tree needs, then chroot; the mounts end with the namespace.
ENTER = r"""
set -e
root=$1; shift
mount -t proc proc "$root/proc"
mkdir -p "$root/dev/shm" && mount -t tmpfs tmpfs "$root/dev/shm"
while [ "$1" != "--" ]; do
  mkdir -p "$root$2"; mount --bind "$1" "$root$2"
  if [ "$3" = ro ]; then mount -o remount,bind,ro "$root$2"; fi
  shift 3
done
shift
exec chroot "$root" "$@"
"""

NUMPY_MISSING = """
import bpy, addon_utils, sys
try:
    bpy.ops.extensions.package_install_files(filepath=sys.argv[-1], repo="user_default",
                                             enable_on_install=True)
except RuntimeError as e:
    print("CVR-REPORT", e, flush=True)
print("CVR-ENABLED", addon_utils.check("bl_ext.user_default.cvr")[1],
      hasattr(bpy.types, "CVR_PT_compressed_volume"), flush=True)
"""


class Unavailable(Exception):
    """The Debian tree cannot be made on this machine."""


def make_root(root: Path) -> None:
    """Debootstrap ``root`` with Blender and the X tools, unless it is already complete."""
    stamp = root / ".cvr-packages"
    if stamp.is_file() and stamp.read_text().split() == list(PACKAGES):
        return
    if os.geteuid() != 0:
        raise Unavailable("making the Debian tree needs root (debootstrap, chroot)")
    if shutil.which("debootstrap") is None:
        raise Unavailable("debootstrap is not installed (apt-get install debootstrap)")
    if not (root / "usr" / "bin" / "apt-get").is_file():
        part = root.with_name(root.name + ".part")
        shutil.rmtree(part, ignore_errors=True)
        part.parent.mkdir(parents=True, exist_ok=True)
        print(f"debootstrap {SUITE} into {root}", flush=True)
        subprocess.run(
            ["debootstrap", "--variant=minbase", SUITE, str(part), MIRROR],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        shutil.rmtree(root, ignore_errors=True)
        part.rename(root)
    shutil.copy("/etc/resolv.conf", root / "etc" / "resolv.conf")
    env = {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "DEBIAN_FRONTEND": "noninteractive"}
    apt = ["chroot", str(root), "apt-get", "-y", "-qq"]
    subprocess.run([*apt, "update"], check=True, env=env)
    subprocess.run(
        [*apt, "install", "--no-install-recommends", *PACKAGES],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
    )
    stamp.write_text("\n".join(PACKAGES) + "\n")


def in_root(root: Path, binds: list[tuple[str, str, str]], argv: list[str], timeout: float):
    """Run ``argv`` (inside the tree, from the checkout) with ``binds`` mounted."""
    flat = [x for bind in binds for x in bind]
    env = [
        "env",
        "-i",
        "PATH=/usr/bin:/bin",
        "HOME=/tmp",
        "LANG=C.UTF-8",
        "BLENDER_USER_RESOURCES=/tmp/cvr-user-resources",
        f"CVR_SHARED_DATA={INSIDE_DATA}",
    ]
    inner = [*env, "sh", "-c", f'rm -rf /tmp/cvr-* && cd {INSIDE_REPO} && exec "$@"', "sh"]
    cmd = ["unshare", "-m", "--propagation", "private", "sh", "-c", ENTER, "sh", str(root)]
    cmd += [*flat, "--", *inner, *argv]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
        return proc.returncode, proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as e:
        out = "".join(
            x.decode("utf-8", "replace") if isinstance(x, bytes) else x
            for x in (e.stdout or "", e.stderr or "")
        )
        return None, out + f"\n(timed out after {timeout:.0f} s)"


def report(results: dict[str, CheckResult], prefix: str) -> bool:
    """Print ``results`` under ``prefix``; True when none failed."""
    for r in results.values():
        print(encode_result(CheckResult(f"{prefix}{r.name}", r.status, r.detail, r.seconds)))
    return all(r.status != "fail" for r in results.values())


def run_all(root: Path, out: Path, zip_path: Path) -> bool:
    binds = [(str(REPO_ROOT), INSIDE_REPO, "ro"), (str(out), INSIDE_OUT, "rw")]
    if shared_data_dir().is_dir():
        binds.append((str(shared_data_dir().resolve()), INSIDE_DATA, "ro"))
    shutil.copy(zip_path, out / "cvr.zip")
    package = f"{INSIDE_OUT}/cvr.zip"
    blender = ["blender", "--factory-startup"]
    ok = True
    rc, text = in_root(
        root,
        binds,
        [
            *blender,
            "--background",
            "--python",
            "tests/blender_runner.py",
            "--",
            "--zip",
            package,
        ],
        timeout=900,
    )
    results = decode_results(text)
    ok &= report(results, "background:") and rc == 0 and len(results) > 0
    if rc != 0 or not results:
        print(text[-4000:])
    rc, text = in_root(
        root,
        binds,
        [
            "xvfb-run",
            "-a",
            "-s",
            SCREEN,
            *blender,
            "--python",
            "tests/blender_ui_session.py",
            "--",
            "--zip",
            package,
            "--out",
            f"{INSIDE_OUT}/screenshots",
        ],
        timeout=900,
    )
    results = decode_results(text)
    ok &= report(results, "window:") and rc == 0 and len(results) > 0
    print("\n".join(line for line in text.splitlines() if line.startswith("measure ")))
    if rc != 0 or not results:
        print(text[-4000:])
    ok &= quit_during_render(root, binds, package, blender)
    ok &= numpy_missing(root, binds, package)
    return ok


def quit_during_render(root: Path, binds: list, package: str, blender: list) -> bool:
    """Blender quit from its window while the Render Volume Layer job runs: no traceback."""
    rc, text = in_root(
        root,
        binds,
        [
            "xvfb-run", "-a", "-s", SCREEN, *blender, "--python", "tests/blender_ui_session.py",
            "--", "--zip", package, "--out", f"{INSIDE_OUT}/screenshots", "quit_during_render",
        ],
        timeout=600,
    )  # fmt: skip
    problems = []
    if "CVR-QUITTING" not in text:
        problems.append("the session did not reach the quit with the job running")
    if "Traceback" in text:
        problems.append("a traceback was printed")
    if rc != 0:
        problems.append(f"Blender exited with status {rc}")
    detail = "; ".join(problems) + (f":\n{text[-3000:]}" if problems else "")
    result = CheckResult("window:quit_during_render", "fail" if problems else "pass", detail, 0.0)
    print(encode_result(result))
    return not problems


def numpy_missing(root: Path, binds: list, package: str) -> bool:
    """Enable the extension with the system NumPy hidden: a message, nothing registered."""
    with tempfile.TemporaryDirectory() as empty:
        hidden = [*binds, (empty, NUMPY_DIR, "ro")]
        _rc, text = in_root(
            root,
            hidden,
            [
                "blender",
                "--factory-startup",
                "--background",
                "--python-expr",
                NUMPY_MISSING,
                "--",
                package,
            ],
            timeout=300,
        )
    want = (
        "CVR-REPORT Error: CVR needs NumPy",
        "apt install python3-numpy",
        "CVR-ENABLED False False",
    )
    missing = [w for w in want if w not in text]
    detail = f"output lacks {missing}:\n{text[-3000:]}" if missing else ""
    result = CheckResult("numpy_missing", "fail" if missing else "pass", detail, 0.0)
    print(encode_result(result))
    return not missing


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="the Debian tree")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "out" / "distro-blender")
    parser.add_argument("--zip", type=Path, help="the package (default: built from here)")
    args = parser.parse_args()
    try:
        make_root(args.root.resolve())
    except Unavailable as e:
        print(f"distribution-built Blender not tested: {e}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    zip_path = args.zip
    if zip_path is None:
        sys.path.insert(0, str(REPO_ROOT))
        from cvr_addon.build import build

        zip_path = build(args.out / "dist")
    ok = run_all(args.root.resolve(), args.out.resolve(), zip_path.resolve())
    print("distribution-built Blender:", "all checks passed" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
