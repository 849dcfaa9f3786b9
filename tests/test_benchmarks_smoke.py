"""Smoke tests of the benchmarks: their quick configurations run end to end.

Only that the benchmark runs and writes a consistent report is checked -- no
timings are asserted (the machine is shared).  The entropy benchmark's quick run
is already exercised by ``tests/test_entropy.py::test_benchmark_quick_smoke``.
Without the sample data the benchmark falls back to a small synthetic volume.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import bench_codec
from benchmarks.common import geomean, md_table, median_time
from core.render import pipeline as render


def test_bench_codec_quick(tmp_path):
    assert bench_codec.main(["--quick", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    data = json.loads((tmp_path / bench_codec.JSON_NAME).read_text())
    for part in bench_codec.PARTS:
        assert part in data, part
    for heading in ("Table 2", "Rate-distortion", "Levers", "Throughput"):
        assert heading in report
    assert "python -m benchmarks.bench_codec --quick" in report
    # Every CVR point of the rate-distortion part meets its PSNR target.
    for vol in data["rd"]["volumes"].values():
        for pts in vol["cvr"].values():
            for target, p in pts.items():
                assert p["psnr"] >= float(target) - 1e-9
                assert p["ratio"] > 1
        for target, p in vol["trivial"].items():
            assert p["psnr"] >= float(target) - 1e-9
    # Table 2: the file-size breakdown adds up to the file.
    for vol in data["table2"]["volumes"].values():
        for row in vol["rows"].values():
            sec = row["at_c10"]["sections"]
            parts = sec["header"] + sec["table"] + sec["index"] + sec["payload"] + sec["framing"]
            assert parts == sec["total"] == row["at_c10"]["bytes"]


def test_bench_codec_single_part_merges(tmp_path):
    assert bench_codec.main(["--quick", "--part", "throughput", "--out", str(tmp_path)]) == 0
    assert bench_codec.main(["--quick", "--part", "levers", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / bench_codec.JSON_NAME).read_text())
    assert "throughput" in data and "levers" in data and "rd" not in data
    report = (tmp_path / "report.md").read_text()
    assert "Throughput" in report and "Levers" in report


def test_trivial_codec_and_interpolation():
    vol = bench_codec.synthetic_smooth(16)
    p = bench_codec.trivial_at(vol, 40.0, iters=30)
    assert p["psnr"] >= 40.0 and p["psnr"] < 40.5
    a = {"psnr": 42.0, "bpv": 2.0}
    b = {"psnr": 38.0, "bpv": 0.5}
    assert bench_codec.interp_rate(42.0, a, b) == pytest.approx(2.0)
    assert bench_codec.interp_rate(40.0, a, b) == pytest.approx(1.0)


def test_common_helpers():
    assert geomean([1.0, 4.0]) == pytest.approx(2.0)
    assert geomean([]) is None
    t, runs = median_time(lambda: None, repeat=3, warmup=1)
    assert len(runs) == 3 and t >= 0
    table = md_table(["a", "b"], [["x", 1.234], ["y", None]])
    assert table.splitlines()[1] == "|---|---:|"
    assert "1.23" in table and "—" in table


def test_scaling_benchmark_quick_run():
    from benchmarks import bench_scaling

    assert bench_scaling.main(["--quick"]) == 0
    out = bench_scaling.ROOT / "results" / "tmp" / "scaling-quick"
    report = (out / "report.md").read_text()
    assert "does not fit the old way" in report
    large = json.loads((out / "large.json").read_text())
    # every step ran in its own process and reported back; the quick run's limit is ample
    for step in ("encode", "render", "decode_raycast", "raycast", "reference"):
        assert large[step]["ok"], (step, large[step])
        assert large[step]["maxrss_MB"] > 0
    assert large["encode"]["psnr_db"] >= 45.0 and large["mse"] < 100
    # the zoom part: every method at every pixel size, against the supersampled reference
    assert "Zoomed-out views" in report
    zoom = json.loads((out / "zoom.json").read_text())["rows"]
    methods = {(r["tf"], r["method"]) for r in zoom}
    assert ("exponential", "balanced, plane at the pixel") in methods
    assert ("xray", "balanced, stored subcubes") in methods
    assert all(np.isfinite(r["mse_ss"]) and r["t"] > 0 for r in zoom)


def test_bench_render_quick(tmp_path):
    """Every part of the render benchmark runs in its smallest configuration."""
    from benchmarks import bench_render

    assert bench_render.main(["--quick", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report_quick.md").read_text()
    data = json.loads((tmp_path / "results_quick.json").read_text())
    for part in bench_render.PARTS:
        assert part in data, part
    for heading in (
        "Table 3",
        "Table 4",
        "Run time against error",
        "Layer compositing levers",
        "Layer compositing: the measurements",
        "Skips",
    ):
        assert heading in report, heading
    levers = data["speed"]["levers"]
    assert levers[0]["case"] == "default" and levers[0]["xray_mse_refmax"] is not None
    assert {r["case"] for r in levers} >= {"default", "slabs=1"}
    assert levers[0]["slabs"] == render.QUALITY_PRESETS["balanced"].slabs_for(8)  # the default
    assert "Pinhole eye inside the volume" in report
    assert "Worker threads" in report
    assert all(r["max_diff"] <= 1e-6 for r in data["threads"]["rows"])
    peers = (tmp_path / "peers_quick.md").read_text()  # the peers part's own report
    assert "python -m benchmarks render --quick" in peers
    if "skipped" not in data["peers"]:
        assert json.loads((tmp_path / "peers_quick.json").read_text())["peers"]["rows"]
        assert {r["renderer"] for r in data["peers"]["rows"]} >= {"VTK", "CVR balanced"}
        assert "VTK against CVR" in peers and (tmp_path / "peers_quick.png").is_file()
        # VTK's cameras see what CVR's views see: on the square views its image is within a
        # few MSE of the ray caster's (a mirrored or flipped pinhole image is in the hundreds)
        vtk_rows = [r for r in data["peers"]["rows"] if r["renderer"] == "VTK"]
        assert {r["camera"] for r in vtk_rows} == {"orthographic", "pinhole"}
        for r in vtk_rows:
            if "voxel/px" not in r["case"]:
                assert r["mse_vs_raycast"] < 30.0, r


def test_bench_accuracy_quick(tmp_path, shared_data_dir):
    """The accuracy benchmark covers every volume, transfer function and renderer."""
    from benchmarks import bench_accuracy

    assert bench_accuracy.main(["--quick", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "accuracy_quick.json").read_text())["rows"]
    assert {r["volume"] for r in rows} == set(bench_accuracy.VOLUMES)
    assert {r["tf"] for r in rows} == set(bench_accuracy.TFS)
    assert {r["renderer"] for r in rows} == set(bench_accuracy.RENDERERS)  # levers included
    assert all(np.isfinite(r["mse"]) and r["mse"] >= 0 for r in rows)
    report = (tmp_path / "accuracy_quick.md").read_text()
    assert report.count("Worst default case") == len(bench_accuracy.VOLUMES)


@pytest.mark.blender
def test_blender_benchmark_quick_run():
    """Both cameras' Blender sessions run and report; CVR's layer is close to its ray casting."""
    import importlib.util

    from blender_support import shared_data_dir

    if importlib.util.find_spec("bpy") is None:
        pytest.skip("the bpy module is not installed in this Python (pip install bpy)")
    if not (shared_data_dir() / "mni152_t1").is_dir():
        pytest.skip(f"the MNI152 sample volume is not in {shared_data_dir()}")
    from benchmarks import bench_blender

    assert bench_blender.main(["--quick"]) == 0
    out = bench_blender.ROOT / "results" / "tmp" / "blender-quick"
    for cam in bench_blender.CAMERAS:
        d = json.loads((out / f"measurements_{cam}.json").read_text())
        assert d["cvr_fourier"]["psnr_db"] > 30, (cam, d["cvr_fourier"])
        assert d["cycles"] and d["cycles"][0]["samples"] == 1
    assert (out / "report.md").read_text().count("| 320x180 |") == 2
