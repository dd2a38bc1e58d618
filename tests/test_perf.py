"""Time and scale tools: the per-stage bench, the scale replay, the batch runner (Dask)."""
from __future__ import annotations

import csv

import pytest
from typer.testing import CliRunner

from slam.bench.batch import make_jobs, run_batch
from slam.bench.pipeline import bench_pipeline, table_rows
from slam.bench.scale import replay
from slam.cli.main import app
from slam.config import load_config
from slam.datasets import get_dataset
from slam.errors import ConfigError
from slam.bench.overrides import apply_overrides, sweep
from slam.simulation import SimParams, simulate

TINY = SimParams(blocks_x=2, blocks_y=2, num_scans=30, num_beams=16, azimuth_steps=360)
FAST = {"loop_closure.descriptor": "scan-context"}


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    simulate(root, seed=0, params=TINY)
    return root


def test_scale_replay_reports_each_checkpoint():
    result = replay(load_config(), size=300, checkpoints=(100, 300, 1000), window=50, loop_every=5, blocks=2)
    assert [c["keyframes"] for c in result["checkpoints"]] == [100, 300]  # 1000 is beyond the replay
    for c in result["checkpoints"]:
        for stage in ("retrieval", "graph_update"):
            assert set(c[stage]) == {"median_ms", "p95_ms", "max_ms"}
            assert 0 < c[stage]["median_ms"] <= c[stage]["p95_ms"] <= c[stage]["max_ms"]
        assert c["rss_mb"] > 0 and c["peak_rss_mb"] > 0
    assert result["checkpoints"][-1]["loops"] > 0  # the route revisits its streets
    assert result["params"]["index_backend"] in ("faiss", "numpy")
    assert result["final_position_error_m"]["max"] < 5.0  # the graph holds together


def test_bench_pipeline_times_every_stage(tiny_world):
    cfg = apply_overrides(load_config(), FAST)
    report = bench_pipeline(get_dataset("kitti", tiny_world, sequence="00"), cfg, num_scans=20)
    stages = report["stages"]
    assert report["num_scans"] == 20 and report["fps"] > 0 and report["peak_memory_mb"] > 0
    for name in ("read", "odometry", "local_map", "descriptor", "retrieval", "graph_update", "local_map_build"):
        assert name in stages, name
    assert stages["odometry"]["per"] == "frame" and stages["odometry"]["calls"] == 20
    assert stages["descriptor"]["per"] == "keyframe" and stages["descriptor"]["calls"] == report["num_keyframes"]
    assert stages["local_map_build"]["inside"] == "local_map"
    shares = sum(m["share"] for m in stages.values() if m["share"] is not None)
    assert shares == pytest.approx(1.0)
    assert 0 < report["loop_closure_share"] < 1 and 0 < report["odometry_share"] < 1
    assert len(table_rows(report)) == len(stages) + 2
    # KISS-ICP ran in its worker beside the rest: its time has no share; KISS-ICP alone came first
    assert report["background_odometry"] and stages["odometry"]["share"] is None
    assert stages["odometry_wait"]["calls"] == 20 and stages["odometry_wait"]["share"] is not None
    alone = report["odometry_alone"]
    assert alone["num_scans"] == 20 and alone["wall_s"] > 0
    assert report["loop_closure_adds"] == pytest.approx(report["wall_s"] / alone["wall_s"] - 1)


def test_bench_pipeline_times_pse_match_sc_parts_inside_the_descriptor(tiny_world):
    cfg = apply_overrides(load_config(), {"loop_closure.descriptor": "pse-match-sc"})
    report = bench_pipeline(get_dataset("kitti", tiny_world, sequence="00"), cfg, num_scans=8, baseline=False)
    stages = report["stages"]
    for name in ("semantics", "projection", "network", "scan_context"):
        assert stages[name]["inside"] == "descriptor" and stages[name]["calls"] == report["num_keyframes"], name
        assert stages[name]["median_ms"] < stages["descriptor"]["median_ms"], name


def test_bench_pipeline_in_one_process_gives_odometry_its_share(tiny_world):
    cfg = apply_overrides(load_config(), {**FAST, "odometry.background": False})
    report = bench_pipeline(get_dataset("kitti", tiny_world, sequence="00"), cfg, num_scans=12, baseline=False)
    assert not report["background_odometry"] and "odometry_alone" not in report
    assert 0 < report["stages"]["odometry"]["share"] < 1


def test_overrides_sweep_and_errors():
    assert sweep(["a.x=1,2", "b.y=true"]) == [{"a.x": 1, "b.y": True}, {"a.x": 2, "b.y": True}]
    assert sweep([]) == [{}]
    cfg = apply_overrides(load_config(), {"loop_closure.scan_context.num_rings": 30, "keyframes.distance_m": 3})
    assert cfg.loop_closure.scan_context.num_rings == 30 and cfg.keyframes.distance_m == 3.0
    assert cfg.loop_closure.scan_context.num_sectors == 60  # siblings keep their values
    for bad in ({"keyframes.distanse_m": 3}, {"nosuch.x": 1}, {"keyframes.distance_m": -1}):
        with pytest.raises(ConfigError):
            apply_overrides(load_config(), bad)


def test_batch_runs_jobs_in_parallel_and_resumes(tiny_world, tmp_path):
    out = tmp_path / "batch"
    jobs = make_jobs([f"{tiny_world}:00"], out, sweep=sweep(["loop_closure.descriptor=scan-context,fast-histogram"]),
                     max_scans=15)
    assert len(jobs) == 2 and len({j.folder for j in jobs}) == 2
    rows = run_batch(jobs, out / "batch.csv", workers=2)
    assert [r["status"] for r in rows] == ["ran", "ran"]
    assert all(r["scans"] == 15 and r["ate_after_m"] is not None for r in rows)
    with open(out / "batch.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["job"] for r in table] == [j.name for j in jobs]
    assert [r["overrides"] for r in table] == ["loop_closure.descriptor=scan-context",
                                               "loop_closure.descriptor=fast-histogram"]
    done = out / jobs[0].name / "metrics.json"
    stamp = done.stat().st_mtime_ns
    (out / jobs[1].name / "metrics.json").unlink()  # the second job must run again, the first not
    res = CliRunner().invoke(app, ["batch", f"{tiny_world}:00", "-o", str(out), "--max-scans", "15", "--workers", "1",
                                   "--set", "loop_closure.descriptor=scan-context,fast-histogram"])
    assert res.exit_code == 0, res.output
    with open(out / "batch.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["status"] for r in table] == ["done before", "ran"]
    assert done.stat().st_mtime_ns == stamp
    assert "batch: 2 jobs" in res.output


def test_batch_rejects_a_bad_override_before_running(tiny_world, tmp_path):
    res = CliRunner().invoke(app, ["batch", str(tiny_world), "-o", str(tmp_path), "--set", "keyframes.nope=1"])
    assert res.exit_code == 1 and "unknown key" in res.output
    assert not (tmp_path / "batch.csv").exists()


def test_bench_commands_print_tables_and_write_json(tiny_world, tmp_path):
    import json

    out = tmp_path / "pipeline.json"
    res = CliRunner().invoke(app, ["bench", "pipeline", "--data", str(tiny_world), "--scans", "12", "-o", str(out),
                                   "--set", "loop_closure.descriptor=scan-context", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "odometry" in res.output and "scans/s" in res.output
    assert json.loads(out.read_text())["num_scans"] == 12
    out = tmp_path / "scale.json"
    res = CliRunner().invoke(app, ["bench", "scale", "--size", "150", "--checkpoints", "100,150", "--window", "50",
                                   "-o", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert [c["keyframes"] for c in json.loads(out.read_text())["checkpoints"]] == [100, 150]
