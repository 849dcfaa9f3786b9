"""Checks of the installed extension in Blender with its user interface, in a real window.

Usage (an X display, for example Xvfb; ``BLENDER_USER_RESOURCES`` as for
``tests/blender_runner.py``; ``xwd`` and ``xdotool`` on the PATH)::

    BLENDER_USER_RESOURCES=/tmp/cvr-ur xvfb-run -s "-screen 0 1280x800x24" \\
        blender --factory-startup --python tests/blender_ui_session.py -- \\
        --zip dist/cvr-0.1.0.zip --out out/ui

Background Blender has no window, no event loop and draws nothing, so what a user
does with the mouse and keyboard happens only here: the import job followed by its
modal handler with a real Esc key press, F12 and the panel's Render button (each
opens a render window and renders in a job), an animation rendered from the
interface, the viewport's proxy in Solid and Material Preview shading, and the
panel.  The steps run one after another from a timer on Blender's event loop; each
prints one ``CVR-CHECK`` line (see tests/blender_support.py).  Screenshots are taken
from the X display with ``xwd`` (Blender's own screenshot operator reads back a
black frame on some software OpenGL stacks), saved as PNG files in ``--out`` and
checked for the volume's pixels.  Blender then quits, with exit status 1 when a step
failed.  ``tests/distro_blender.py`` runs this in a distribution-built Blender.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import struct
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import blender_runner as runner  # noqa: E402
from blender_support import CheckResult, encode_result, headsq_path  # noqa: E402

Step = Callable[[runner.Session], Iterator[float]]
STEPS: dict[str, Step] = {}
#: Seconds a step may wait for Blender (an import, a render job) before it fails.
WAIT_LIMIT = 300.0


#: Steps run only when named: each ends the session itself.
FINAL_STEPS: dict[str, Step] = {}


def step(func: Step) -> Step:
    """Register a step (a generator that yields the seconds to wait before it goes on)."""
    STEPS[func.__name__.removeprefix("step_")] = func
    return func


def final_step(func: Step) -> Step:
    """Register a step that ends the session (run only when named on the command line)."""
    FINAL_STEPS[func.__name__.removeprefix("step_")] = func
    return func


def bpy():
    import bpy as _bpy

    return _bpy


def window():
    return bpy().context.window_manager.windows[0]


def area_of(kind: str):
    area = next((a for a in window().screen.areas if a.type == kind), None)
    runner.expect(area is not None, f"the window has no {kind} area")
    return area


@contextlib.contextmanager
def ui(kind: str | None = None):
    """Operator context of the main window (and of its first area of type ``kind``)."""
    win = window()
    kw: dict = {"window": win, "screen": win.screen}
    if kind is not None:
        area = area_of(kind)
        kw.update(area=area, region=next(r for r in area.regions if r.type == "WINDOW"))
    with bpy().context.temp_override(**kw):
        yield


def wait_until(cond: Callable[[], bool], what: str, limit: float = WAIT_LIMIT) -> Iterator:
    """Yield to the event loop until ``cond()``; the number of waits is returned."""
    deadline, waits = time.monotonic() + limit, 0
    while not cond():
        runner.expect(time.monotonic() < deadline, f"{what}: still waiting after {limit:.0f} s")
        waits += 1
        yield 0.05
    return waits


# ----------------------------------------------------------------- screenshots of the display


def read_xwd(data: bytes):
    """An X window dump (``xwd -root``, 24/32-bit TrueColor) as RGB uint8 (H, W, 3), top first."""
    import numpy as np

    head = struct.unpack(">25I", data[:100])
    size, width, height, order = head[0], head[4], head[5], head[7]
    bpp, stride, masks, ncolors = head[11], head[12], head[14:17], head[19]
    runner.expect(bpp == 32, f"xwd: {bpp} bits per pixel (expected 32)")
    words = np.frombuffer(
        data, "<u4" if order == 0 else ">u4", height * stride // 4, size + 12 * ncolors
    ).reshape(height, stride // 4)[:, :width]
    shifts = [(m & -m).bit_length() - 1 for m in masks]
    return np.stack([(words >> s) & 0xFF for s in shifts], axis=-1).astype(np.uint8)


def screenshot_area(area, out: Path):
    """The pixels of ``area`` of the main window from the X display, saved as ``out``."""
    import numpy as np

    with ui():
        bpy().ops.wm.redraw_timer(type="DRAW_WIN_SWAP", iterations=1)
    dump = subprocess.run(["xwd", "-root", "-silent"], capture_output=True, check=True).stdout
    screen = read_xwd(dump)
    win = window()
    top = screen.shape[0] - (win.y + area.y + area.height)  # Blender counts from the bottom
    left = win.x + area.x
    pixels = screen[max(top, 0) : top + area.height, max(left, 0) : left + area.width]
    rgba = np.concatenate([pixels, np.full(pixels.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    out.write_bytes(runner.addon("core.image.png").encode_png(np.ascontiguousarray(rgba)))
    return pixels.astype(np.int16)


def settled_screenshot(area, out: Path, limit: float = 120.0) -> Iterator[float]:
    """Screenshots of ``area`` until two in a row agree (shaders compiled, jobs drawn)."""
    import numpy as np

    deadline, last = time.monotonic() + limit, None
    while True:
        pixels = screenshot_area(area, out)
        if last is not None and np.array_equal(pixels, last):
            return pixels
        runner.expect(time.monotonic() < deadline, f"{out.name}: the view kept changing")
        last = pixels
        yield 1.0


def changed_fraction(a, b, level: int = 12) -> float:
    """Fraction of pixels whose largest channel difference exceeds ``level`` (of 255)."""
    import numpy as np

    return float(np.mean(np.abs(a - b).max(axis=-1) > level))


# ------------------------------------------------------------------------------------ steps


@step
def step_install(s: runner.Session) -> Iterator[float]:
    """Install and enable the package from the interface's window."""
    with ui():
        runner.check_isolated(s)
        runner.check_install(s)
    yield 0.1


def headsq_object(s: runner.Session):
    obj = s.data.get("headsq")
    runner.expect(obj is not None and obj.name in bpy().data.objects, "no imported CT head")
    return bpy().data.objects[obj.name]


@step
def step_import_modal(s: runner.Session) -> Iterator[float]:
    """The import runs as a job: the event loop keeps turning, the object arrives."""
    path = headsq_path()
    if not path.is_file():
        raise runner.Skip(f"shared data missing: {path}")
    runner.reset()
    before = runner.scene_state()
    with ui("VIEW_3D"):
        got = bpy().ops.cvr.import_volume(
            "EXEC_DEFAULT", filepath=str(path), run_in_background=True
        )
    runner.expect(got == {"RUNNING_MODAL"}, f"the import did not start a job: {got}")
    waits = yield from wait_until(
        lambda: len(bpy().data.objects) > len(before["objects"]), "the modal import"
    )
    runner.expect(waits >= 1, "the import finished before the operator returned")
    obj = runner.only_new_object(before)
    runner.expect(obj.cvr.is_cvr, "the imported object is not a CVR volume")
    s.data["headsq"] = obj


def import_thread_alive() -> bool:
    return any(t.name == "cvr-import" and t.is_alive() for t in threading.enumerate())


@step
def step_import_escape(s: runner.Session) -> Iterator[float]:
    """Esc pressed on the keyboard (xdotool) while an import runs: nothing is added."""
    import numpy as np

    src = s.scratch / "noise.npy"
    np.save(src, np.random.default_rng(0).random((160, 160, 160), np.float32))
    before = runner.scene_state()
    with ui("VIEW_3D"):
        got = bpy().ops.cvr.import_volume(
            "EXEC_DEFAULT", filepath=str(src), run_in_background=True, block=4
        )
    runner.expect(got == {"RUNNING_MODAL"}, f"the import did not start a job: {got}")
    yield 0.2
    win = window()
    x, y = win.x + win.width // 2, win.y + win.height // 2
    subprocess.run(["xdotool", "mousemove", str(x), str(y), "key", "Escape"], check=True)
    yield from wait_until(lambda: not import_thread_alive(), "the cancelled import's worker")
    yield 1.0  # the modal handler's next timer event ends the operator
    runner.expect(runner.scene_state() == before, "a cancelled import changed the scene")


@step
def step_panel(s: runner.Session) -> Iterator[float]:
    """The Properties editor's Object tab draws the Compressed Volume panel."""
    obj = headsq_object(s)
    b = bpy()
    b.context.view_layer.objects.active = obj
    big = area_of("VIEW_3D")  # the window's largest area shows the Properties editor
    big.type = "PROPERTIES"
    try:
        yield 0.5
        big.spaces.active.context = "OBJECT"
        region = next(r for r in big.regions if r.type == "WINDOW")
        yield 0.5
        with b.context.temp_override(window=window(), area=big, region=region):
            for _ in range(4):  # add-on panels come after Blender's own
                b.ops.view2d.scroll_down(page=True)
        yield 0.5
        shown = screenshot_area(big, s.data["out"] / "panel.png")
        obj.cvr.is_cvr = False  # the panel's poll: not a CVR volume, no panel
        yield 0.5
        plain = screenshot_area(big, s.data["out"] / "panel_not_cvr.png")
    finally:
        obj.cvr.is_cvr = True
        big.type = "VIEW_3D"
    frac = changed_fraction(shown, plain)
    runner.expect(frac > 0.02, f"the panel changes only {frac:.1%} of the Properties editor")


@step
def step_viewport_proxy(s: runner.Session) -> Iterator[float]:
    """The proxy built from the coefficients shows in Solid and Material Preview shading."""
    obj = headsq_object(s)
    b = bpy()
    for o in b.context.view_layer.objects:
        o.select_set(o == obj)
    b.context.view_layer.objects.active = obj
    with ui("VIEW_3D"):
        runner.expect(b.ops.cvr.build_preview() == {"FINISHED"}, "Build Preview failed")
        b.ops.view3d.view_axis(type="FRONT")
        b.ops.view3d.view_selected()
    kids = runner.addon("cvr_addon.preview").previews_of(obj)
    runner.expect(len(kids) == 1, f"previews {kids}")
    s.data["preview_type"] = kids[0].type
    shading = area_of("VIEW_3D").spaces.active.shading
    for mode in ("SOLID", "MATERIAL"):  # Material Preview first compiles its shaders
        shading.type = mode
        shot = s.data["out"] / f"viewport_{mode.lower()}"
        kids[0].hide_viewport = False
        shown = yield from settled_screenshot(area_of("VIEW_3D"), shot.with_suffix(".png"))
        kids[0].hide_viewport = True
        hidden = yield from settled_screenshot(area_of("VIEW_3D"), Path(f"{shot}_off.png"))
        frac = changed_fraction(shown, hidden)
        s.data[f"proxy_pixels_{mode.lower()}"] = frac
        runner.expect(frac > 0.01, f"{mode}: the proxy covers only {frac:.2%} of the viewport")
    kids[0].hide_viewport = False


def proxy_colour(s: runner.Session, name: str, rgb: tuple) -> Iterator[float]:
    """Every stop of the Colour Ramp set to ``rgb`` (its opacity kept), left to the event
    loop's depsgraph update; returns the mean colour of the proxy's pixels in Material
    Preview (those that change when it is hidden), 0..255."""
    import numpy as np

    obj = headsq_object(s)
    for e in obj.cvr.ramp.color_ramp.elements:
        e.color = (*rgb, e.color[3])  # an edit inside the ramp: no property update fires
    yield 0.5
    preview = runner.addon("cvr_addon.preview")
    yield from wait_until(
        lambda: all(
            k.get(preview.RAMP_KEY) == preview.ramp_fingerprint(obj)
            for k in preview.previews_of(obj)
        ),
        "the proxy to follow the ramp",
        limit=30.0,
    )
    kids = preview.previews_of(obj)
    shot = s.data["out"] / f"viewport_ramp_{name}"
    shown = yield from settled_screenshot(area_of("VIEW_3D"), shot.with_suffix(".png"))
    kids[0].hide_viewport = True
    hidden = yield from settled_screenshot(area_of("VIEW_3D"), Path(f"{shot}_off.png"))
    kids[0].hide_viewport = False
    mask = np.abs(shown - hidden).max(axis=-1) > 12
    runner.expect(mask.mean() > 0.01, f"{name} ramp: the proxy covers {mask.mean():.2%}")
    return shown[mask].mean(axis=0)


@step
def step_proxy_follows_ramp(s: runner.Session) -> Iterator[float]:
    """Material Preview shows the proxy in the Colour Ramp's colours and follows edits of
    the ramp's stops made while the event loop turns."""
    obj = headsq_object(s)
    b = bpy()
    preview = runner.addon("cvr_addon.preview")
    obj.cvr.transfer_function = "TABLE"  # makes the ramp; its update refreshes the proxy
    if not preview.previews_of(obj):
        b.context.view_layer.objects.active = obj
        with ui("VIEW_3D"):
            runner.expect(b.ops.cvr.build_preview() == {"FINISHED"}, "Build Preview failed")
    area_of("VIEW_3D").spaces.active.shading.type = "MATERIAL"
    for name, rgb, channel in (("red", (1.0, 0.05, 0.05), 0), ("green", (0.05, 1.0, 0.05), 1)):
        mean = yield from proxy_colour(s, name, rgb)
        s.data[f"proxy_{name}_rgb"] = [round(float(v), 1) for v in mean]
        others = [float(mean[c]) for c in range(3) if c != channel]
        runner.expect(
            float(mean[channel]) > 1.5 * max(others) + 10,
            f"{name} ramp: the proxy's pixels average {mean.round(1).tolist()}",
        )


def render_job(**kw) -> Iterator[float]:
    """F12 (or Ctrl F12): ``render.render`` invoked from the window, followed to its end."""
    b = bpy()
    with ui("VIEW_3D"):
        got = b.ops.render.render("INVOKE_DEFAULT", **kw)
    runner.expect(got == {"RUNNING_MODAL"}, f"render.render returned {got}")
    yield from wait_until(lambda: not b.app.is_job_running("RENDER"), "the render job")
    yield 0.2


def render_result(path: Path):
    """The Render Result image saved with the scene's settings: RGBA (H, W, 4)."""
    bpy().data.images["Render Result"].save_render(str(path))
    return runner.exr_rgba(runner.exr_channels(path)[0])


def composited_scene(s: runner.Session, mode: str, plain_name: str):
    """The runner's Cycles scene with the ball volume, its plain frame, then Setup
    Compositing in ``mode``: (volume object, plain RGBA)."""
    b = bpy()
    with ui():
        obj = runner.cycles_scene(s)
    b.context.scene.render.image_settings.exr_codec = "ZIP"  # what exr_channels reads
    plain = runner.plain_frame(s.scratch / plain_name)
    with ui():
        runner.expect(b.ops.cvr.setup_compositing(mode=mode) == {"FINISHED"}, "setup")
    return obj, plain


@step
def step_f12(s: runner.Session) -> Iterator[float]:
    """F12 with Setup Compositing: the volume over the scene; hidden: the scene alone."""
    obj, plain = composited_scene(s, "ALPHA_OVER", "ui_plain.exr")
    want = runner.frame(s.scratch / "ui_exec.exr")
    runner.expect_volume_shown(want, plain, "render.render from a script")
    yield from render_job()
    got = render_result(s.scratch / "ui_f12.exr")
    runner.expect_frame(got, want, "F12 against the same render from a script", tol=2e-2)
    obj.hide_render = True
    yield from render_job()
    runner.expect_frame(render_result(s.scratch / "ui_f12_hidden.exr"), plain, "F12, hidden")
    obj.hide_render = False


@step
def step_render_button(s: runner.Session) -> Iterator[float]:
    """The panel's Render Volume Layer button, pressed in the window."""
    b = bpy()
    out = s.scratch / "button_layer.exr"
    with ui("VIEW_3D"):
        got = b.ops.cvr.render("INVOKE_DEFAULT", filepath=str(out))
    runner.expect(got == {"RUNNING_MODAL"}, f"cvr.render returned {got}")
    yield from wait_until(out.is_file, "the Render Volume Layer job")  # written atomically
    layer = runner.exr_rgba(runner.exr_channels(out)[0])
    runner.expect(float(layer[..., 3].max()) > 0.5, "the button's layer shows no volume")


@step
def step_animation(s: runner.Session) -> Iterator[float]:
    """Ctrl F12 over frames 1-3 with the volume hidden on frame 2 only."""
    obj, plain = composited_scene(s, "Z_COMBINE", "ui_anim_plain.exr")
    scene = bpy().context.scene
    for f, hidden in ((1, False), (2, True), (3, False)):
        obj.hide_render = hidden
        obj.keyframe_insert("hide_render", frame=f)
    scene.frame_start, scene.frame_end = 1, 3
    r = scene.render
    r.use_compositing = True
    r.image_settings.exr_codec = "ZIP"
    r.filepath = str(s.scratch / "ui_anim_####.exr")
    r.use_file_extension = False
    yield from render_job(animation=True)
    for f in (1, 2, 3):
        got = runner.exr_rgba(runner.exr_channels(s.scratch / f"ui_anim_{f:04d}.exr")[0])
        if f == 2:
            runner.expect_frame(got, plain, "frame 2 (volume hidden)", tol=2e-2)
        else:
            runner.expect_volume_shown(got, plain, f"frame {f}")


@final_step
def step_quit_during_render(s: runner.Session) -> Iterator[float]:
    """The Render Volume Layer button pressed, then Blender quit while its job runs: the job
    must stop quietly (``tests/distro_blender.py`` reads the session's output for a
    traceback and for the line printed here just before quitting)."""
    b = bpy()
    with ui():
        runner.cycles_scene(s)
    r = b.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 2560, 1440, 100  # a long job
    out = s.scratch / "quit_layer.exr"
    with ui("VIEW_3D"):
        got = b.ops.cvr.render("INVOKE_DEFAULT", filepath=str(out))
    runner.expect(got == {"RUNNING_MODAL"}, f"cvr.render returned {got}")
    yield 0.3
    runner.expect(not out.exists(), "the job ended before Blender was quit: make it longer")
    print("CVR-QUITTING with the Render Volume Layer job running", flush=True)
    with ui():
        b.ops.wm.quit_blender()
    yield 30.0  # Blender exits before this


# ----------------------------------------------------------------------------------- driver


def run_steps(s: runner.Session, names: list[str]) -> Iterator[float]:
    """Run the steps in order, printing one result line each; ``s.data["failed"]`` at the end."""
    failed = False
    for name in names:
        t0 = time.perf_counter()
        try:
            yield from {**STEPS, **FINAL_STEPS}[name](s)
            result = CheckResult(name, "pass", "", time.perf_counter() - t0)
        except runner.Skip as e:
            result = CheckResult(name, "skip", str(e), time.perf_counter() - t0)
        except Exception as e:  # noqa: BLE001 - report every failure, keep going
            detail = "".join(traceback.format_exception(e)).strip()
            result = CheckResult(name, "fail", detail, time.perf_counter() - t0)
        failed |= result.status == "fail"
        print("\n" + encode_result(result), flush=True)
    for key, value in s.data.items():
        if key.startswith("proxy_") or key == "preview_type":
            print(f"measure {key} = {value}", flush=True)
    s.data["failed"] = failed


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else []
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "steps", nargs="*",
        help=f"default: all ({', '.join(STEPS)}); also {', '.join(FINAL_STEPS)} (ends it)",
    )  # fmt: skip
    parser.add_argument("--zip", type=Path, required=True, help="the extension package")
    parser.add_argument("--out", type=Path, required=True, help="folder for the screenshots")
    parser.add_argument("--scratch", type=Path, help="folder for files the steps write")
    args = parser.parse_args(argv)
    b = bpy()
    if b.app.background or not os.environ.get("BLENDER_USER_RESOURCES"):
        print("run Blender with its window and BLENDER_USER_RESOURCES set", file=sys.stderr)
        os._exit(2)
    args.out.mkdir(parents=True, exist_ok=True)
    scratch = args.scratch or args.out / "scratch"
    scratch.mkdir(parents=True, exist_ok=True)
    s = runner.Session(zip_path=args.zip.resolve(), scratch=scratch.resolve())
    s.data["out"] = args.out.resolve()
    names = ["install", *[n for n in args.steps or STEPS if n != "install"]]
    steps = run_steps(s, names)

    def tick() -> float | None:
        try:
            return next(steps)
        except StopIteration:
            sys.stdout.flush()
            os._exit(1 if s.data["failed"] else 0)  # quit_blender would always exit 0

    # persistent: the steps load files (read_homefile), which would end a plain timer
    b.app.timers.register(tick, first_interval=2.0, persistent=True)


if __name__ == "__main__":
    main()
