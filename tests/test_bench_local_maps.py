"""`pse-slam bench slam`: one SLAM run per local-map kind, compared side by side, resumable."""
import csv
import json

from typer.testing import CliRunner

from slam.cli.main import app
from slam.simulation import SimParams, simulate

TINY = SimParams(blocks_x=2, blocks_y=2, num_beams=16, azimuth_steps=360)


def test_bench_slam_runs_each_kind_and_resumes(tmp_path):
    data = tmp_path / "town"
    simulate(data, seed=1, num_scans=30, params=TINY)
    out = tmp_path / "cmp"
    args = ["bench", "slam", str(data), "-s", "00", "--local-maps", "dom, scan", "--descriptor", "scan-context",
            "--max-scans", "30", "--output", str(out), "--no-progress"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((out / "comparison.csv").open()))
    assert [r["local_map"] for r in rows] == ["dom", "scan"]
    assert all(float(r["ate_before_m"]) >= 0 and float(r["fps"]) > 0 for r in rows)
    for kind in ("dom", "scan"):
        assert (out / kind / "poses_kitti.txt").is_file()
        assert f"kind: {kind}" in (out / kind / "config.yaml").read_text()
    stamp = (out / "dom" / "metrics.json").stat().st_mtime_ns
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and (out / "dom" / "metrics.json").stat().st_mtime_ns == stamp  # reused
    assert json.loads((out / "comparison.json").read_text())[0]["local_map"] == "dom"
    bad = CliRunner().invoke(app, [*args[:5], "dom,octree", *args[6:]])
    assert bad.exit_code != 0 and "octree" in bad.output
