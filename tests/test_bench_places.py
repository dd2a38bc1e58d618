"""`pse-slam bench places`: recall from ranks, the quick run end to end, resuming without recomputing."""
import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from slam.bench import places as bench_places
from slam.bench.places import REFERENCE, Method, Pass, make_setup, recall_hits, run_bench, top_k, true_match_ranks
from slam.cli.main import app
from slam.errors import ConfigError
from slam.simulation import SimParams
from slam.simulation.places import PlaceWorld

TINY = SimParams(num_beams=16, blocks_x=2, blocks_y=2)


def test_recall_from_a_hand_made_distance_matrix():
    n = 5
    truth = np.arange(n)
    perfect = 1.0 - np.eye(n)
    assert recall_hits(perfect, truth) == {"recall@1": n, "recall@10": n, "recall@1%": n}
    reversed_ = np.eye(n) * 10.0  # the true match is always the farthest
    assert list(true_match_ranks(reversed_, truth)) == [n - 1] * n
    assert recall_hits(reversed_, truth)["recall@1"] == 0 and recall_hits(reversed_, truth)["recall@10"] == n
    # Asymmetric: query i's true match is third closest; the transposed matrix would rank it differently.
    third = np.array([[2, 0, 1, 5], [9, 3, 1, 2], [0, 7, 8, 1], [4, 6, 5, 9]], dtype=float)
    assert list(true_match_ranks(third, np.arange(4))) == [2, 2, 3, 3]
    assert list(true_match_ranks(third.T, np.arange(4))) == [1, 1, 3, 3]
    perm = np.array([2, 0, 3, 1])  # references stored in another order: the truth follows them
    assert list(true_match_ranks(third[:, perm], np.argsort(perm))) == [2, 2, 3, 3]
    # Ties and NaN count against the query: a constant or broken descriptor finds nothing.
    assert recall_hits(np.ones((n, n)), truth)["recall@1"] == 0
    nan_true = perfect.copy()
    nan_true[0, 0] = np.nan
    assert recall_hits(nan_true, truth)["recall@1"] == n - 1


def test_top_k_is_one_percent_of_the_database():
    assert top_k(26)["recall@1%"] == 1 and top_k(150)["recall@1%"] == 2 and top_k(1000)["recall@1%"] == 10


def test_quick_cli_writes_every_file_and_skips_a_broken_method(tmp_path, monkeypatch):
    monkeypatch.setitem(bench_places.METHODS, "broken", Method("no-such-descriptor"))
    out = tmp_path / "bench"
    res = CliRunner().invoke(app, ["bench", "places", "--quick", "--max-places", "3", "--shifts", "4", "--turns",
                                   "180", "--methods", "scan-context,fast-histogram,broken", "--output", str(out),
                                   "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "broken skipped" in res.output and "Traceback" not in res.output
    rows = list(csv.DictReader((out / "recall.csv").open()))
    assert {r["method"] for r in rows} == {"scan-context", "fast-histogram"} and len(rows) == 2
    assert all(0.0 <= float(r[k]) <= 1.0 for r in rows for k in ("recall@1", "recall@10", "recall@1%"))
    assert all(r["shift_m"] == "4.0" and r["turn_deg"] == "180.0" and r["queries"] == "3" for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["seeds"] == [1000] and "broken" in summary["skipped"]
    sc = summary["methods"]["scan-context"]
    assert sc["places"] == 3 and sc["queries"] == 3 and sc["describe_calls"] == 6 and sc["ms_mean"] > 0
    assert sc["paper_cells"] is None and sc["all_cells"]["cells"] == 1  # a 180 deg turn is outside the paper's cells
    for name in ("scan-context", "fast-histogram"):
        assert (out / f"heatmap_{name}.png").read_bytes()[:4] == b"\x89PNG"


def test_resume_reuses_rows_and_refuses_other_settings(tmp_path, monkeypatch):
    calls = []
    original = PlaceWorld.local_map
    monkeypatch.setattr(PlaceWorld, "local_map", lambda self, *a, **k: calls.append(a[1]) or original(self, *a, **k))
    kw = {"seeds": [1000], "max_places": 3, "shifts_m": [6], "sim": TINY, "azimuth_steps": 256}
    out = tmp_path / "bench"
    first = run_bench(make_setup(turns_deg=[90], **kw), ["scan-context"], out, progress=False)
    assert len(calls) == 6  # 3 places x (reference + one cell)
    ref_file = out / "rows" / "scan-context" / "w1000_ref.npz"
    stamp = ref_file.stat().st_mtime_ns

    again = run_bench(make_setup(turns_deg=[90], **kw), ["scan-context"], out, progress=False)
    assert len(calls) == 6 and ref_file.stat().st_mtime_ns == stamp
    assert again.summary["methods"] == first.summary["methods"]

    grown = run_bench(make_setup(turns_deg=[90, 180], **kw), ["scan-context"], out, progress=False)
    assert len(calls) == 9 and ref_file.stat().st_mtime_ns == stamp  # only the new cell was generated
    cell = grown.summary["methods"]["scan-context"]
    assert cell["queries"] == 6 and cell["describe_calls"] == 9
    s_ref = np.load(ref_file)["s"]
    s_query = np.load(out / "rows" / "scan-context" / f"w1000_{Pass('d6_t180', 6, 180).name}.npz")["s"]
    assert np.allclose(np.abs(s_query - s_ref), 6.0)  # shifted along the route by exactly the cell's shift

    with pytest.raises(ConfigError, match="other settings"):
        run_bench(make_setup(turns_deg=[90], spacing_m=30.0, **kw), ["scan-context"], out, progress=False)
    run_bench(make_setup(turns_deg=[90], spacing_m=30.0, **kw), ["scan-context"], out, resume=False, progress=False)
    assert len(calls) == 15 and ref_file.stat().st_mtime_ns != stamp
    assert REFERENCE.car_seed == 0 and Pass("d6_t90", 6, 90).car_seed != Pass("d6_t180", 6, 180).car_seed


def test_local_map_kinds_side_by_side_on_drive_passes(tmp_path):
    setup = make_setup(seeds=[1000], max_places=2, shifts_m=[2], turns_deg=[0], sim=TINY, azimuth_steps=256,
                       local_maps=["dom", "accumulate", "scan"])
    res = run_bench(setup, ["scan-context"], tmp_path / "bench", progress=False)
    methods = res.summary["methods"]
    assert set(methods) == {"scan-context@dom", "scan-context@accumulate", "scan-context@scan"}
    assert all(m["queries"] == 2 and m["places"] == 2 for m in methods.values())
    assert "drive pass" in res.summary["protocol"]
    rows = list(csv.DictReader((tmp_path / "bench" / "recall.csv").open()))
    assert {r["method"] for r in rows} == set(methods)
    with pytest.raises(ConfigError, match="unknown local map"):
        make_setup(local_maps=["octree"])


def test_drive_pass_has_moving_cars_that_move():
    from slam.simulation.drive import MOVING_CAR, centre_index, drive_pass

    world = PlaceWorld(1000, TINY, azimuth_steps=256)
    s = float(world.choose_places(25.0)[0]) + 20.0
    scans = drive_pass(world, world.scene(world.pass_cars(0)), s, np.random.default_rng(0), cars=6)
    assert len(scans) == 31 and centre_index() == 20
    assert np.allclose(scans[20].T_world_sensor, world.pose(s))
    moving = [sc.labels == MOVING_CAR for sc in scans]
    assert sum(m.any() for m in moving) > 20  # the car ahead is seen nearly all along
    # the cars move in the world: their points drift between the first and the last scans
    first = scans[0].points[moving[0]] @ scans[0].T_world_sensor[:3, :3].T + scans[0].T_world_sensor[:3, 3]
    last = scans[-1].points[moving[-1]] @ scans[-1].T_world_sensor[:3, :3].T + scans[-1].T_world_sensor[:3, 3]
    assert np.linalg.norm(first.mean(axis=0) - last.mean(axis=0)) > 5.0
