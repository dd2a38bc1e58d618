"""Tests of the world families beside the town (slam/simulation/families.py) and of training on them."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from slam.errors import ConfigError
from slam.simulation import SimParams
from slam.simulation.mesh import BUILDING, FENCE, OTHER_STRUCTURE, TRUNK, VEGETATION
from slam.simulation.route import plan_route
from slam.simulation.world import World, build_world

FAMILIES = ("town", "suburb", "industrial")


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    return {name: build_world(SimParams(world=name), 3) for name in FAMILIES}


def area(world: World, labels) -> float:
    """Total triangle area (m^2) of the static mesh with one of `labels`."""
    v, t = world.static.vertices, world.static.triangles[np.isin(world.static.labels, labels)]
    return float(0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1).sum())


def route_xy(world: World, name: str, seed: int = 3) -> np.ndarray:
    p = SimParams(world=name)
    return plan_route(world, p, seed, 300).pose_at(np.arange(300) / p.scan_rate_hz)[:, :2, 3]


def test_families_are_built_by_other_rules(worlds):
    town, suburb, industrial = (worlds[n] for n in FAMILIES)
    # the suburb is dominated by vegetation: as much crown and hedge as wall, several times the town's share
    assert area(suburb, [VEGETATION, TRUNK]) / area(suburb, [BUILDING]) > 3 * (
        area(town, [VEGETATION, TRUNK]) / area(town, [BUILDING]))
    assert area(suburb, [FENCE]) > area(town, [FENCE])
    # the industrial estate: container stacks and roof plant, which no other world has; few trees
    assert area(industrial, [OTHER_STRUCTURE]) > 0 and area(town, [OTHER_STRUCTURE]) == 0
    assert area(industrial, [VEGETATION]) / area(industrial, [BUILDING]) < 0.5 * (
        area(town, [VEGETATION]) / area(town, [BUILDING]))
    # long vehicles parked at the kerb, which the town never has
    assert industrial.car_slots[:, 4].max() > 6.0 and town.car_slots[:, 4].max() < 5.0


def test_buildings_stand_back_from_the_route_by_family(worlds):
    """Wide arterial roads keep industrial walls far from the car; suburban houses stand behind gardens."""
    far = {}
    for name, world in worlds.items():
        c = world.static.vertices[world.static.triangles[world.static.labels == BUILDING]].mean(axis=1)
        d, _ = cKDTree(c[:, :2]).query(route_xy(world, name))
        far[name] = float(np.median(d))
    assert far["industrial"] > far["town"] + 5.0
    assert far["suburb"] > far["town"]


def test_family_worlds_are_reproducible_and_differ_by_seed():
    a, b = build_world(SimParams(world="suburb"), 5), build_world(SimParams(world="suburb"), 5)
    c = build_world(SimParams(world="suburb"), 6)
    assert np.array_equal(a.static.vertices, b.static.vertices) and np.array_equal(a.car_slots, b.car_slots)
    assert len(a.static.triangles) != len(c.static.triangles) or not np.allclose(a.static.vertices, c.static.vertices)


def test_family_scan_sees_its_world():
    """A ray-cast scan of each family returns points of that family's classes only."""
    from slam.simulation.places import PlaceWorld

    for name, expect in (("suburb", VEGETATION), ("industrial", BUILDING)):
        world = PlaceWorld(4, SimParams(world=name), num_scans=200, scan_offsets_m=(0.0,), azimuth_steps=256)
        scene = world.scene(world.pass_cars(0))
        labels = np.concatenate([world.local_map(scene, s, np.random.default_rng(0)).local_map.labels
                                 for s in (40.0, 90.0, 140.0)])
        assert len(labels) > 3000 and np.count_nonzero(labels == expect) > 0.02 * len(labels)


def test_training_world_specs_name_the_family():
    from slam.cli.train import family_worlds, world_recipe
    from slam.training.places import WorldRecipe

    assert family_worlds("100-101,suburb:100-102,903") == [
        ("town", 100, False), ("town", 101, False), ("suburb", 100, False), ("suburb", 101, False),
        ("suburb", 102, False), ("suburb", 903, False)]
    assert family_worlds("industrial:900") == [("industrial", 900, False)]
    with pytest.raises(ConfigError, match="unknown world family 'forest'"):
        family_worlds("forest:1")
    base = WorldRecipe()
    town, suburb, single = world_recipe(base, "town", False), world_recipe(base, "suburb", False), \
        world_recipe(base, "suburb", True)
    assert town.tag() == base.tag()  # the town's caches keep their names
    assert len({town.tag(), suburb.tag(), single.tag()}) == 3 and single.scan_offsets_m == (0.0,)


def test_train_on_a_family_and_fine_tune_records_the_starting_weights(tmp_path):
    """Tiny training on a town and a suburb world, validated on an industrial one; a fine-tune of its
    weights scores them first, as epoch 0, so a fine-tune that never beats them keeps them."""
    import json

    import torch
    from typer.testing import CliRunner

    from slam.cli.main import app

    runner = CliRunner()
    common = ["train", "--tiny", "--cache", str(tmp_path / "cache"), "--no-progress", "--val-world", "industrial:3"]
    first = runner.invoke(app, common + ["--out", str(tmp_path / "a"), "--worlds", "1,suburb:2",
                                         "--weights-out", str(tmp_path / "a.pt")])
    assert first.exit_code == 0, first.output
    assert "validating on industrial world 3" in first.output
    assert len(list((tmp_path / "cache").glob("world_2_*.npz"))) == 1
    assert len(list((tmp_path / "cache").glob("world_3_*.npz"))) == 1
    second = runner.invoke(app, common + ["--out", str(tmp_path / "b"), "--worlds", "suburb:2",
                                          "--init", str(tmp_path / "a.pt")])
    assert second.exit_code == 0, second.output
    assert second.output.startswith("training on") and "\nepoch 0 recall@1" in second.output
    history = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=False)["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2]
    meta = json.dumps(history[0])
    assert "recall@1" in meta
