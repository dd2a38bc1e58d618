"""The back-end with external odometry, saved sessions joined by a later run, and relocalization.

One small synthetic town (32 beams) drives a route that returns to its start; the "user's odometry"
is its ground truth with a heading bias, so loop closure has drift to remove.
"""
import numpy as np
import pytest
from typer.testing import CliRunner

from slam import geometry
from slam.backend import LoopClosureBackend
from slam.cli.main import app
from slam.config import load_config
from slam.datasets import get_dataset
from slam.datasets.base import Subsequence
from slam.odometry.external import ExternalOdometry
from slam.errors import ConfigError, DataError
from slam.evaluation.trajectory import ate
from slam.relocalize import Relocalizer
from slam.runner import run_sequence
from slam.session import load_session
from slam.simulation import SimParams, simulate

SMALL = SimParams(blocks_x=3, blocks_y=2, explore_edges=3, revisit_edges=1, num_scans=400,
                  num_beams=32, azimuth_steps=900)


def drifted(gt: np.ndarray, yaw_deg_per_m: float = 0.03) -> np.ndarray:
    """Ground-truth steps integrated with a heading bias (deg per metre)."""
    out = [gt[0]]
    for a, b in zip(gt[:-1], gt[1:]):
        step = geometry.inv(a) @ b
        step[:3, :3] = geometry.rot_z(np.radians(yaw_deg_per_m * np.linalg.norm(step[:3, 3]))) @ step[:3, :3]
        out.append(geometry.orthonormalize(out[-1] @ step))
    return np.stack(out)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("town")
    simulate(root, seed=0, params=SMALL)
    return get_dataset("kitti", root, sequence="00")


def _run_backend(world, config=None):
    """The back-end fed the whole world with the drifted odometry: (backend, odometry)."""
    odometry = drifted(world.gt_poses)
    backend = LoopClosureBackend(config)
    stamps = world.stamps()
    for i in range(len(world)):
        frame = world[i]
        backend.add(stamps[i], frame.points, odometry[i], labels=frame.labels)
    backend.finish()
    return backend, odometry


def _loop_errors(backend, world) -> list[tuple[int, int, float, float]]:
    """(query scan, match scan, metres, degrees) of each accepted loop against the truth."""
    out = []
    for loop in backend.loops:
        if loop.accepted:
            truth = geometry.inv(world.gt_poses[loop.match_scan]) @ world.gt_poses[loop.query_scan]
            out.append((loop.query_scan, loop.match_scan, *geometry.pose_error(truth, loop.T_match_query)))
    return out


@pytest.fixture(scope="module")
def backend_run(world):
    return _run_backend(world)


def test_backend_removes_external_odometry_drift(backend_run, world):
    backend, odometry = backend_run
    poses = backend.trajectory()
    assert poses.shape == (len(world), 4, 4)
    accepted = [loop for loop in backend.loops if loop.accepted]
    assert accepted and not any(loop.in_map for loop in accepted)
    before, after = ate(world.gt_poses, odometry).trans.rmse, ate(world.gt_poses, poses).trans.rmse
    assert after < 0.5 * before, (before, after)
    # the edge noise was fitted to the loops at the end (pose_graph.fit_noise, external by default)
    fitted = backend.pipeline.noise_scales
    assert (fitted is not None and fitted.loops >= 10) == (len(accepted) >= backend.config.pose_graph.fit_noise_min_loops)
    # every accepted loop measures the true relative pose; on this sparse 32-beam town the refined maps
    # (odometry.external.refine_maps) slide along the street where this odometry's steps are exact but
    # for the heading bias: the largest loop error is over 1 m, under it with the maps at its poses
    # (docs/results.md 27, 28)
    for _, _, metres, degrees in _loop_errors(backend, world):
        assert metres < 1.5 and degrees < 5.0


def test_refined_maps_that_keep_the_external_step_where_weak_give_loops_within_the_wrong_loop_bound(world):
    """odometry.external.refine_weak_ratio: on this sparse town the registration's translation along the
    street is weak and the default refined maps slide there (the 1.5 m bound above); keeping the
    external step along such directions keeps every loop within 1 m of the truth (docs/results.md 28)."""
    backend, odometry = _run_backend(world, load_config(odometry={"external": {"refine_weak_ratio": 3.0}}))
    errors = _loop_errors(backend, world)
    assert len(errors) >= 10
    for query, match, metres, degrees in errors:
        assert metres < 1.0 and degrees < 5.0, (query, match, metres, degrees)
    assert ate(world.gt_poses, backend.trajectory()).trans.rmse < 0.3 * ate(world.gt_poses, odometry).trans.rmse


def test_backend_loops_take_the_external_covariance_scale_on_unrefined_maps():
    """The back-end is fed an external odometry's poses: where its maps are merged at them
    (refine_maps off) its loops' covariance is scaled for it; refined maps' loops are not."""
    backend = LoopClosureBackend(load_config(None, odometry={"external": {"refine_maps": False}}))
    assert backend.pipeline.loop_closer.verifier.scale == backend.config.verification.external_covariance_scale > 1
    assert LoopClosureBackend().pipeline.loop_closer.verifier.scale == 1.0


def test_backend_refuses_time_going_backwards_and_bad_poses():
    backend = LoopClosureBackend()
    points = np.random.default_rng(0).uniform(-20, 20, (2000, 3))
    backend.add(0.0, points, np.eye(4))
    with pytest.raises(DataError, match="does not come after"):
        backend.add(0.0, points, np.eye(4))
    with pytest.raises(DataError, match="rigid transform"):
        backend.add(0.1, points, np.full((4, 4), np.nan))
    assert len(backend) == 1


def test_backend_reports_a_jump_and_down_weights_its_edge():
    backend = LoopClosureBackend()
    points = np.random.default_rng(0).uniform(-20, 20, (2000, 3))
    for i in range(30):
        T = geometry.make(t=[1.0 * i + (25.0 if i >= 20 else 0.0), 0.0, 0.0])
        backend.add(0.1 * i, points, T)
    assert backend.jumps == [20]
    assert backend.pipeline.jumps == 1


@pytest.fixture(scope="module")
def sessions(world, tmp_path_factory):
    """Session A over scans [0, 250) with its odometry; run B over [150, 400) joined to it."""
    out = tmp_path_factory.mktemp("sessions")
    config = load_config()
    odo = drifted(world.gt_poses)
    n = len(world)

    def external(start, stop):
        return ExternalOdometry(odo[start:stop], np.ones(stop - start, bool), None, [], "drifted gt", "index")

    run_sequence(Subsequence(world, 0, 250), config, out / "a", progress=False, odometry=external(0, 250),
                 save_to=out / "map_a")
    run_b = run_sequence(Subsequence(world, 150, n), config, out / "b", progress=False, odometry=external(150, n),
                         session=load_session(out / "map_a"), save_to=out / "map_ab")
    return out, run_b


def test_second_session_is_placed_in_the_first_sessions_map(sessions, world):
    out, run_b = sessions
    assert run_b.metrics["session"]["aligned"]
    assert run_b.metrics["session"]["loops_into_map_accepted"] >= 2
    assert (out / "b" / "session_loops.csv").is_file()
    joined = load_session(out / "map_ab")
    assert len(joined.scan_poses) == 250 + len(world) - 150
    # No alignment: where both drove (scans 150..249), B's poses must land on A's, in A's frame.
    a_part, b_part = joined.scan_poses[150:250], joined.scan_poses[250:350]
    err = np.linalg.norm(a_part[:, :3, 3] - b_part[:, :3, 3], axis=1)
    assert np.median(err) < 0.5, np.median(err)
    assert joined.num_keyframes > load_session(out / "map_a").num_keyframes


# Single raw scans of this small 32-beam world: PSE-Match on the geometric segmenter does not find
# them (issue 21), Scan Context does; the test is about relocalization itself, not the descriptor.
# The map is made with ground-truth odometry, so its local maps stay at those poses (refine_maps off):
# re-registered on these sparse scans they slide along the street by up to 0.5 m (docs/results.md 27).
RAW_SCANS = load_config(None, loop_closure={"descriptor": "scan-context"}, odometry={"external": {"refine_maps": False}})


@pytest.fixture(scope="module")
def gt_map(world, tmp_path_factory):
    """A session mapped over scans [0, 250) with ground-truth odometry: an undistorted map."""
    out = tmp_path_factory.mktemp("gt_map")
    part = Subsequence(world, 0, 250)
    odometry = ExternalOdometry(part.gt_poses, np.ones(len(part), bool), None, [], "ground truth", "index")
    run_sequence(part, RAW_SCANS, out / "run", progress=False, odometry=odometry, save_to=out / "map")
    return load_session(out / "map")


def test_relocalize_finds_a_turned_shifted_scan_and_is_lost_elsewhere(gt_map, world):
    from slam.simulation.places import PlaceWorld

    relocalizer = Relocalizer(gt_map, RAW_SCANS)
    town = PlaceWorld(0, params=SMALL, num_scans=len(world))
    T_world_map = town.route.pose_at(np.array([world.stamps()[0]]))[0]
    rng = np.random.default_rng(3)
    scene = town.scene(town.pass_cars(5))
    s_mapped = np.interp(world.stamps()[200] + town.route.t0, town.route.t, town.route.s)
    for s, turn in ((s_mapped - 60.0, 180.0), (s_mapped - 120.0, 90.0)):
        T = town.pose(s, turn)
        T[:3, 3] += 2.5 * T[:3, 1]
        scan = town.lidar.scan(scene, lambda t, T=T: np.repeat(T[None], len(t), axis=0), 0.0, rng)
        r = relocalizer.locate(scan.points.astype(np.float64), scan.labels)
        assert r.found, r.tried
        metres, degrees = geometry.pose_error(geometry.inv(T_world_map) @ T, r.T_map_scan)
        assert metres < 1.0 and degrees < 5.0
    other = PlaceWorld(7, params=SMALL, num_scans=len(world))
    T = other.pose(100.0, 45.0)
    scan = other.lidar.scan(other.scene(other.pass_cars(1)), lambda t: np.repeat(T[None], len(t), axis=0), 0.0, rng)
    assert not relocalizer.locate(scan.points.astype(np.float64), scan.labels).found


def test_session_errors_name_the_folder_and_problem(sessions, tmp_path):
    out, _ = sessions
    with pytest.raises(DataError, match="not a session folder"):
        load_session(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in (out / "map_a").iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    (bad / "maps.npz").write_bytes((bad / "maps.npz").read_bytes()[:1000])
    with pytest.raises(DataError, match="maps.npz"):
        load_session(bad)
    with pytest.raises(ConfigError, match="scan-context"):
        Relocalizer(load_session(out / "map_a"), load_config(None, loop_closure={"descriptor": "scan-context"}))


def test_run_with_odometry_file_of_wrong_length_names_the_file(world, tmp_path):
    odo = tmp_path / "odo.txt"
    np.savetxt(odo, geometry.to_kitti_rows(world.gt_poses[:10]))
    res = CliRunner().invoke(app, ["run", str(world.seq_dir.parents[1]), "--sequence", "00", "--odometry", str(odo),
                                   "--output", str(tmp_path / "r"), "--no-progress"])
    assert res.exit_code == 1
    assert "odo.txt" in res.output and "10 poses" in res.output


def test_candidates_farther_than_the_odometry_can_drift_are_not_verified():
    from slam.keyframes import Keyframe
    from slam.loop_closer import LoopCloser
    from slam.timing import StageTimer

    config = load_config(None, loop_closure={"descriptor": "fast-histogram"})
    closer = LoopCloser(config.loop_closure, config.verification, StageTimer())
    old, new = Keyframe(0, 0, 0.0, np.eye(4), travelled=0.0), Keyframe(1, 100, 10.0, np.eye(4), travelled=100.0)
    poses = {0: np.eye(4)}
    for gap, plausible in ((15.0, True), (50.0, False)):  # bound: 10 m + 10% of 100 m
        poses[1] = geometry.make(t=[gap, 0.0, 0.0])
        assert closer._plausible(new, old, poses.__getitem__, None) is plausible
    assert closer._plausible(new, old, poses.__getitem__, lambda _id: False)  # frames unknown: no bound
