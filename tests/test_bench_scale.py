"""`bench scale` drives the default back-end (gate and group check) and the bare graph side by side."""
import json

import numpy as np
import pytest

from slam.bench.scale import BACKENDS, loop_covariance, main, replay
from slam.config import load_config


@pytest.fixture(scope="module")
def both():
    return replay(load_config(), size=400, checkpoints=(200, 400), window=100, blocks=2, backends=BACKENDS,
                  wrong_share=0.2, seed=1)


def test_both_backends_report_each_checkpoint_with_the_parts(both):
    assert [c["keyframes"] for c in both["checkpoints"]] == [200, 400]
    last = both["checkpoints"][-1]
    assert set(last["backends"]) == set(BACKENDS) and last["loops"] > 0 and last["wrong_loops"] > 0
    assert last["graph_update"] == last["backends"]["checks"]["graph_update"]  # the first backend on top
    for name, b in last["backends"].items():
        g = b["graph_update"]
        assert 0 < g["median_ms"] <= g["p95_ms"] <= g["max_ms"], name
        assert b["graph_update_with_loop"] is not None and b["optimize_with_loop"]["calls"] > 0
    checks, bare = last["backends"]["checks"], last["backends"]["bare"]
    assert checks["offer"]["calls"] == checks["optimize_with_loop"]["calls"]  # every loop is offered to the gate
    assert checks["group_check"]["calls"] > 0 and 0 < checks["share_of_time"]["group_check"] < 1
    assert bare["group_check"] is None and checks["share_of_time"]["offer"] > bare["share_of_time"]["offer"]


def test_the_checks_keep_the_wrong_loops_out_and_the_bare_graph_takes_all(both):
    checks, bare = both["final"]["checks"], both["final"]["bare"]
    s = checks["consistency"]
    assert s["offered"] == both["checkpoints"][-1]["loops"] and s["injected"] == both["checkpoints"][-1]["wrong_loops"]
    assert s["injected_in_graph"] == 0 and s["gated"] + s["group_rejected"] >= s["injected"]
    assert bare["loops_in_graph"] == s["offered"]
    assert checks["final_position_error_m"]["max"] < 5.0


def test_loop_covariance_is_a_valid_anisotropic_covariance():
    rng = np.random.default_rng(0)
    C = loop_covariance(rng)
    sig = np.sqrt(np.diag(C))
    assert C.shape == (6, 6) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.all(sig[:3] < np.radians(0.31)) and sig[3] >= 0.02 and np.all(sig[4:] <= 0.03)


def test_main_prints_the_tables_and_writes_the_report(tmp_path, capsys):
    out = tmp_path / "scale.json"
    main(["--size", "150", "--checkpoints", "100,150", "--window", "50", "--compare", "--no-progress", "-o", str(out)])
    text = capsys.readouterr().out
    assert "graph update" in text and "checks" in text and "bare" in text
    assert [c["keyframes"] for c in json.loads(out.read_text())["checkpoints"]] == [100, 150]
    main(["--size", "120", "--checkpoints", "120", "--window", "50", "--no-consistency", "--no-progress",
          "-o", str(out)])
    assert list(json.loads(out.read_text())["final"]) == ["bare"]
