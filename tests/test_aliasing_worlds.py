"""Tests of the perceptual-aliasing worlds (slam/simulation/aliasing.py): repeated blocks, corridors, car park."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from slam.simulation import SimParams, simulate
from slam.simulation.aliasing import ROW_DEPTH_M, SLOT_WIDTH_M, revisit_pairs
from slam.simulation.mesh import BUILDING, CAR, FENCE, PARKING, POLE, ROAD, SIDEWALK, TERRAIN
from slam.simulation.route import plan_route
from slam.simulation.world import World, build_world

ALIASING = ("repeated", "corridor", "car_park")
GROUND = (ROAD, SIDEWALK, TERRAIN, PARKING)


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    return {name: build_world(SimParams(world=name), 0) for name in ("town", *ALIASING)}


def centroids(world: World) -> np.ndarray:
    return world.static.vertices[world.static.triangles].mean(axis=1)


def cell(world: World, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Triangle centroids (K,3) relative to block (i, j)'s corner and their labels (K,), of the block's cell
    [xs[i], xs[i+1]) x [ys[j], ys[j+1]) (the block, its sidewalks, half of each street around it)."""
    c, g = centroids(world), world.grid
    inside = (c[:, 0] >= g.xs[i]) & (c[:, 0] < g.xs[i + 1]) & (c[:, 1] >= g.ys[j]) & (c[:, 1] < g.ys[j + 1])
    return c[inside] - [g.xs[i], g.ys[j], 0.0], world.static.labels[inside]


def matched_fraction(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], tol: float = 1e-6) -> float:
    """Fraction of a's centroids that have one of b's, of the same label, within tol metres."""
    d, k = cKDTree(b[0]).query(a[0], distance_upper_bound=tol)
    ok = np.isfinite(d)
    return float(np.mean(ok & (b[1][np.minimum(k, len(b[1]) - 1)] == a[1])))


def test_params_presets_and_town_dump_unchanged():
    town = SimParams().model_dump(mode="json")
    assert "world" not in town and "repeat_jitter" not in town  # the town's world.json is as before
    corridor = SimParams(world="corridor")
    assert corridor.blocks_x == 2 and corridor.terrain_amplitude_m == 0.0 and corridor.margin_trees == 0
    assert SimParams(world="corridor", blocks_x=3).blocks_x == 3  # given values win over the preset
    dump = corridor.model_dump(mode="json")
    assert dump["world"] == "corridor" and SimParams(**dump) == corridor
    assert SimParams(world="repeated", repeat_jitter=0.1).model_dump()["repeat_jitter"] == 0.1
    with pytest.raises(ValueError):
        SimParams(world="maze")


@pytest.mark.parametrize("name", ALIASING)
def test_world_builds_and_is_deterministic(name: str, worlds: dict[str, World]):
    w, again, other = worlds[name], build_world(SimParams(world=name), 0), build_world(SimParams(world=name), 1)
    for a, b in ((w.static.vertices, again.static.vertices), (w.static.labels, again.static.labels),
                 (w.car_slots, again.car_slots)):
        assert np.array_equal(a, b)
    differs = (len(w.static.vertices) != len(other.static.vertices)
               or not np.array_equal(w.static.vertices, other.static.vertices)
               or not np.array_equal(w.car_slots, other.car_slots))
    assert differs
    assert 20_000 < len(w.static.triangles) < 400_000  # about the town's building and casting cost


def test_repeated_blocks_repeat_exactly_and_nearly(worlds: dict[str, World]):
    w = worlds["repeated"]
    g = w.grid
    assert len(set(np.round(np.diff(g.xs), 6))) == 1 and np.allclose(np.diff(g.xs), np.diff(g.ys))
    base = cell(w, 1, 1)
    assert len(base[0]) > 1000 and np.isin([BUILDING, POLE], base[1]).all()
    for i, j in ((2, 1), (1, 2), (0, 0), (3, 2)):
        other = cell(w, i, j)
        assert len(other[0]) == len(base[0])
        assert matched_fraction(other, base) == 1.0  # block + pitch: the same triangles, same labels
    # the parked-car slots repeat too (which are occupied still changes per visit)
    s = w.car_slots
    in_cell = lambda i, j: s[(s[:, 0] >= g.xs[i]) & (s[:, 0] < g.xs[i + 1]) & (s[:, 1] >= g.ys[j])  # noqa: E731
                             & (s[:, 1] < g.ys[j + 1])][:, :2] - [g.xs[i], g.ys[j]]
    a, b = in_cell(1, 1), in_cell(2, 1)
    assert len(a) == len(b) and (len(a) == 0 or cKDTree(a).query(b)[0].max() < 1e-6)
    # near repeats: with repeat_jitter, about that fraction of the lots is drawn afresh in each block; the
    # street furniture still repeats
    near = build_world(SimParams(world="repeated", repeat_jitter=0.3), 0)

    def kept(label: int) -> float:  # fraction of near's triangles of a label that are the exact world's
        a, b = near.static.labels == label, w.static.labels == label
        return matched_fraction((centroids(near)[a], near.static.labels[a]), (centroids(w)[b], w.static.labels[b]))

    assert 0.5 < kept(BUILDING) < 0.9 and kept(POLE) == 1.0


def test_corridor_has_little_structure(worlds: dict[str, World]):
    town, corridor = worlds["town"], worlds["corridor"]

    def clutter(w: World) -> float:  # fraction of triangles neither ground nor wall
        return float(np.mean(~np.isin(w.static.labels, (*GROUND, BUILDING))))

    assert clutter(town) > 0.1 and clutter(corridor) < 0.01
    assert len(corridor.static.triangles) < 0.6 * len(town.static.triangles)
    assert len(corridor.car_slots) == 0
    labels = set(np.unique(corridor.static.labels).tolist())
    assert labels <= {*GROUND, BUILDING, POLE}
    # the walls: one box per block and four around the grid, all the same height
    walls = corridor.static.vertices[corridor.static.triangles[corridor.static.labels == BUILDING]]
    assert len(walls) == 12 * (2 * 2 + 4)
    assert np.ptp(walls[..., 2].max(axis=1)[walls[..., 2].max(axis=1) > 1.0]) < 1e-6
    g = corridor.grid
    assert np.diff(g.xs).min() > 150 and np.diff(g.ys).max() < 50  # long narrow blocks


def test_car_park_has_a_slot_lattice_and_no_buildings(worlds: dict[str, World]):
    w = worlds["car_park"]
    labels = set(np.unique(w.static.labels).tolist())
    assert BUILDING not in labels and FENCE not in labels and {ROAD, PARKING, POLE} <= labels
    s, g = w.car_slots, w.grid
    assert len(s) > 300
    # each car noses up to its aisle: |y - aisle| - length / 2 is one value
    dy = np.abs(s[:, 1, None] - g.ys[None]).min(axis=1)
    assert np.ptp(dy - s[:, 4] / 2) < 1e-6 and dy.max() + s[:, 4].max() / 2 < g.road_half + ROW_DEPTH_M
    # along a row the slots sit on a lattice of SLOT_WIDTH_M (plus a few cm of parking slop)
    row = s[(np.abs(s[:, 1] - s[0, 1]) < 1.0) & (s[:, 0] < g.xs[1])]
    gaps = np.diff(np.sort(row[:, 0]))
    assert len(row) > 10 and np.all(np.abs(gaps - SLOT_WIDTH_M) < 0.4)
    assert np.all(np.abs(np.cos(s[:, 3])) < 0.15)  # perpendicular to the aisles
    # light poles on a regular lattice: the same x positions on every row line, row lines evenly spaced
    v = w.static.vertices[np.unique(w.static.triangles[w.static.labels == POLE])]
    base = v[v[:, 2] < 0.01, :2]
    n, comp = connected_components(cKDTree(base).sparse_distance_matrix(cKDTree(base), 0.5))
    poles = np.array([base[comp == k].mean(axis=0) for k in range(n)])
    xs, ys = np.unique(np.round(poles[:, 0], 2)), np.unique(np.round(poles[:, 1], 2))
    assert len(xs) >= g.xs.size - 1 and len(ys) == g.ys.size + 1 and len(poles) == len(xs) * len(ys)
    assert np.ptp(np.diff(ys)) < 0.02 and np.ptp(np.diff(xs)[::2]) < 0.02


@pytest.mark.parametrize("name", ALIASING)
@pytest.mark.parametrize("seed", [0, 3])
def test_route_revisits_in_both_directions(name: str, seed: int):
    p = SimParams(world=name)
    world = build_world(p, seed)
    route = plan_route(world, p, seed, p.num_scans)
    T = route.pose_at(np.arange(p.num_scans) / p.scan_rate_hz)
    same, opposite = revisit_pairs(T, min_gap=300, radius_m=3.0)
    assert same > 100 and opposite > 100
    assert len(route.epoch_starts) >= 3  # parked cars change between visits


def test_aliasing_sequence_written_with_its_world(tmp_path: Path):
    p = SimParams(world="car_park", azimuth_steps=360)
    seq = simulate(tmp_path / "cp", seed=0, num_scans=3, params=p)
    meta = json.loads((seq / "world.json").read_text())
    assert meta["complete"] and meta["params"]["world"] == "car_park"
    lab = np.fromfile(seq / "labels" / "000002.label", dtype=np.uint32) & 0xFFFF
    assert {ROAD, PARKING, CAR} <= set(np.unique(lab).tolist())
    again = simulate(tmp_path / "again", seed=0, num_scans=3, params=p)
    for rel in ("velodyne/000002.bin", "labels/000001.label", "times.txt"):
        assert (again / rel).read_bytes() == (seq / rel).read_bytes()


def test_cli_simulate_corridor(tmp_path: Path):
    from slam.cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["simulate", str(tmp_path / "c"), "--world", "corridor", "--scans", "3"])
    assert res.exit_code == 0, res.output
    seq = tmp_path / "c" / "sequences" / "00"
    assert len(list((seq / "velodyne").glob("*.bin"))) == 3
    assert json.loads((seq / "world.json").read_text())["params"]["world"] == "corridor"
    lab = np.fromfile(seq / "labels" / "000000.label", dtype=np.uint32) & 0xFFFF
    assert BUILDING in lab
    bad = runner.invoke(app, ["simulate", str(tmp_path / "x"), "--world", "maze", "--scans", "1"])
    assert bad.exit_code == 1 and "unknown world" in bad.output
