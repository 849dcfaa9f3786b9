"""Worker threads (core.workers): the image does not depend on the thread count, and
the count comes from ``threads=``, ``--threads`` or ``CVR_THREADS``, checked in one place.

The pieces the threads share are cut by work alone; the tests shrink the piece, band and
warp-block sizes so that a small volume is cut into many of them and every parallel
stage runs with more than one piece.
"""

from __future__ import annotations

import numpy as np
import pytest
from bounded_run import assert_one_line_error, run_cli
from phantoms import blob_phantom

from core import codec, workers
from core.errors import CvrSettingsError
from core.format import cvrfile
from core.render import (
    RenderOptions,
    TransferFunction,
    layers,
    orthographic_view,
    render,
    shear_warp,
)
from core.render.perspective import framing_camera, look_at
from core.volume import as_volume

THREADS = (1, 2, 3)
SHAPE = (36, 40, 44)


@pytest.fixture(scope="module")
def cv():
    return codec.encode(as_volume(blob_phantom(SHAPE)), codec.EncodeSettings(block=4, psnr=45))


@pytest.fixture
def small_pieces(monkeypatch):
    """Pieces, bands and warp blocks a few hundred pixels each: every stage is cut."""
    monkeypatch.setattr(workers, "PIECE_PIXELS", 1 << 11)
    monkeypatch.setattr(workers, "PIECE_MIN_ITEMS", 2)
    monkeypatch.setattr(layers, "BAND_PIXELS", 1 << 8)
    monkeypatch.setattr(shear_warp, "WARP_BAND_PIXELS", 1 << 8)


def _table() -> TransferFunction:
    ramp = np.linspace(0.0, 1.0, 5)
    colour = np.column_stack([ramp, 1.0 - ramp, 0.5 * ramp])
    return TransferFunction("table", 1.0, opacity_table=ramp**2, color_table=colour)


TFS = {
    "xray": lambda: TransferFunction("xray", 0.05),
    "exponential": lambda: TransferFunction("exponential", 1.0),
    "linear": lambda: TransferFunction("linear", 1.0),
    "table": _table,
}


def _views(shape):
    centre = (np.asarray(shape, float) - 1) / 2
    return {
        "orthographic": orthographic_view(shape, (0.3, 0.5, 0.81), size=(72, 64), pixel_size=0.9),
        "pinhole": framing_camera(shape, (0.4, -0.3, 0.85), 2.0, 64),
        "inside": look_at(centre + (2.0, -1.0, -3.0), centre + (0.0, 0.0, 20.0), 48, 40, 30.0),
    }


def _same_for_every_count(cv, view, tf, **kw):
    """Render with each of THREADS; assert the images (and depths) agree within 1e-6."""
    results = {t: render(cv, view, tf, threads=t, **kw) for t in THREADS}
    ref = results[1]
    scale = max(1.0, float(np.abs(ref.rgba).max()))  # X-ray colour is an unbounded sum
    for t, res in results.items():
        assert res.stats.threads == t
        np.testing.assert_allclose(res.rgba, ref.rgba, rtol=0, atol=1e-6 * scale)
        seen = np.isfinite(ref.depth)
        np.testing.assert_array_equal(np.isfinite(res.depth), seen)
        alpha = ref.rgba[..., 3][seen]
        assert np.all(alpha * np.abs(res.depth[seen] - ref.depth[seen]) <= 1e-4)
    return ref


@pytest.mark.parametrize("tf", list(TFS))
@pytest.mark.parametrize("view", ["orthographic", "pinhole"])
def test_thread_count_does_not_change_the_image(cv, small_pieces, view, tf):
    ref = _same_for_every_count(cv, _views(cv.shape)[view], TFS[tf]())
    assert ref.rgba[..., 3].max() > 0.2 or tf == "xray"


@pytest.mark.parametrize("quality", ["fast", "high", "paper"])
@pytest.mark.parametrize("view", ["orthographic", "pinhole"])
def test_thread_count_does_not_change_any_preset(cv, small_pieces, view, quality):
    _same_for_every_count(cv, _views(cv.shape)[view], TFS["exponential"](), quality=quality)


@pytest.mark.parametrize("tf", ["xray", "exponential"])
def test_thread_count_does_not_change_split_or_coarse_views(cv, small_pieces, tf):
    _same_for_every_count(cv, _views(cv.shape)["inside"], TFS[tf]())  # near box + zones
    coarse = orthographic_view(cv.shape, (0.3, 0.5, 0.81), pixel_size=4.0)
    _same_for_every_count(cv, coarse, TFS[tf](), quality="fast")  # super-blocks


def test_default_pieces_give_the_same_image(cv):
    """Without shrinking anything (the sizes a render really uses)."""
    _same_for_every_count(cv, _views(cv.shape)["orthographic"], TFS["exponential"]())


def test_pieces_depend_on_the_work_alone(monkeypatch):
    monkeypatch.setattr(workers, "PIECE_MIN_ITEMS", 2)
    items = np.arange(100)
    pieces = workers.split_work(items, 10, budget=250)
    assert len(pieces) == 4 and np.array_equal(np.concatenate(pieces), items)
    assert len(workers.split_work(items, 1, budget=10**6)) == 1
    assert len(workers.split_work(items[:3], 10**6, budget=1)) == 1  # too few to cut


def test_workers_keep_the_order_and_raise_the_first_error():
    w = workers.Workers(3)
    assert w.map(lambda x: x * x, list(range(20))) == [x * x for x in range(20)]

    def fail(x):
        if x in (3, 7):
            raise ValueError(f"piece {x}")
        return x

    with pytest.raises(ValueError, match="piece 3"):
        w.map(fail, list(range(10)))
    assert w.bands(10, 4) == [(0, 5), (5, 10)]
    assert workers.Workers(1).bands(10, 1) == [(0, 10)]


@pytest.mark.parametrize("threads", [1, 3])
def test_imap_streams_in_order_with_a_bounded_window_read_lazily(threads):
    import threading
    import time

    w = workers.Workers(threads)
    pulled, running, peak = [], [0], [0]
    lock = threading.Lock()

    def pieces():
        for i in range(12):
            pulled.append(i)
            yield i

    def slow(x):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        time.sleep(0.01 * ((x * 7) % 3))  # finishing out of order
        with lock:
            running[0] -= 1
        return x * x

    got = []
    for r in w.imap(slow, pieces()):
        # never more than the window ahead of what the caller has taken
        assert len(pulled) <= len(got) + threads
        got.append(r)
    assert got == [x * x for x in range(12)]
    assert peak[0] <= threads


def test_imap_raises_in_order_and_closing_it_cancels_the_rest():
    import time

    w = workers.Workers(2)
    started = []

    def fail(x):
        started.append(x)
        time.sleep(0.005)
        if x == 2:
            raise ValueError(f"piece {x}")
        return x

    it = w.imap(fail, range(50))
    assert [next(it), next(it)] == [0, 1]
    with pytest.raises(ValueError, match="piece 2"):
        next(it)
    it = w.imap(fail, range(50))
    next(it)
    it.close()
    time.sleep(0.05)
    assert len(started) < 12  # the pieces not yet started were not run


def test_thread_count_sources_and_checks(cv, monkeypatch):
    view = orthographic_view(cv.shape, (0.3, 0.5, 0.81))
    tf = TFS["exponential"]()
    monkeypatch.setenv(workers.THREADS_ENV, "2")
    assert render(cv, view, tf).stats.threads == 2  # the environment's default
    assert render(cv, view, tf, threads=3).stats.threads == 3  # the argument wins
    assert RenderOptions(threads=1).resolved().threads == 1
    monkeypatch.delenv(workers.THREADS_ENV)
    assert workers.resolve_threads() >= 1  # the cores
    stats = render(cv, view, tf, threads=1).stats
    assert stats.cpu_seconds > 0 and stats.seconds > 0
    for bad in (0, -1, 2.5, "x", True, workers.MAX_THREADS + 1):
        with pytest.raises(CvrSettingsError, match="threads"):
            render(cv, view, tf, threads=bad)
    for bad in ("zero", "0", "-2", "1.5", "3 threads"):
        monkeypatch.setenv(workers.THREADS_ENV, bad)
        with pytest.raises(CvrSettingsError, match="CVR_THREADS"):
            render(cv, view, tf)
    monkeypatch.setenv(workers.THREADS_ENV, "")  # empty: as if unset
    assert render(cv, view, tf).stats.threads == workers.resolve_threads(None)


@pytest.fixture(scope="module")
def cvr_file(tmp_path_factory, cv):
    path = tmp_path_factory.mktemp("threads") / "vol.cvr"
    cvrfile.write(path, cv)
    return path


def test_cli_takes_threads_from_the_flag_and_the_environment(cvr_file, tmp_path, monkeypatch):
    from core.image import exr

    out = tmp_path / "a.exr"
    res = run_cli(["render", cvr_file, "-o", out, "--threads", "2"])
    assert res.returncode == 0, res.stderr
    attrs = exr.read_exr(out)[1]
    assert attrs["cvr.threads"] == 2 and attrs["cvr.cpu_seconds"] > 0
    monkeypatch.setenv(workers.THREADS_ENV, "3")
    res = run_cli(["render", cvr_file, "-o", out])
    assert res.returncode == 0, res.stderr
    assert exr.read_exr(out)[1]["cvr.threads"] == 3


@pytest.mark.parametrize("bad", ["0", "-3", "two", "1.5", "100000"])
def test_cli_refuses_bad_thread_counts_in_one_line(cvr_file, tmp_path, monkeypatch, bad):
    out = tmp_path / "b.exr"
    res = run_cli(["render", cvr_file, "-o", out, "--threads", bad])
    assert_one_line_error(res, "--threads", "whole number of threads")
    monkeypatch.setenv(workers.THREADS_ENV, bad)
    res = run_cli(["render", cvr_file, "-o", out])
    assert_one_line_error(res, "CVR_THREADS", "whole number of threads")
    assert not out.exists()
