"""External odometry covariances and extrinsic: absolute pose covariances turned into step
covariances, steps compounded along a keyframe edge, base_link odometry moved to the LiDAR.

Conventions checked (GTSAM Pose3): tangent xi = (omega rad, v m), right perturbation T Exp(xi).
The Monte Carlo tests sample poses the way each convention defines them and compare the
empirical covariance of the result with the computed one; the wrong alternatives (the absolute
as the relative, sums without the adjoint, no frame change, ROS order) must fail the same check.
"""
from __future__ import annotations

import logging
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_datasets import make_cloud
from test_odometry_source import assert_poses, header, odometry_msg, trajectory, write_odometry_bag

from slam import geometry
from slam.config import load_config
from slam.datasets.base import Frame
from slam.datasets.rosbag import read_bag_odometry, read_static_tf, ros_covariance, tf_chain
from slam.errors import ConfigError, DataError
from slam.odometry import external as ex
from slam.pipeline import SlamPipeline

N = 20000  # Monte Carlo samples: eigenvalues of the whitened empirical covariance within ~0.04 of 1
TOL = 0.1  # the check: every whitened eigenvalue within 10 % of 1


def pose(rpy, t) -> np.ndarray:
    return geometry.make(Rotation.from_euler("xyz", rpy).as_matrix(), t)


def spd(sigmas, rng) -> np.ndarray:
    """A correlated covariance with about these standard deviations."""
    A = np.diag(sigmas) @ (np.eye(6) + 0.3 * rng.standard_normal((6, 6)))
    return A @ A.T


def exp(xi: np.ndarray) -> np.ndarray:
    return np.stack([gtsam.Pose3.Expmap(x).matrix() for x in xi])


def log(T: np.ndarray) -> np.ndarray:
    return np.stack([gtsam.Pose3.Logmap(gtsam.Pose3(t)) for t in T])


def mismatch(C_emp: np.ndarray, C: np.ndarray) -> float:
    """max |eig(L^-1 C_emp L^-T) - 1|, L L^T = C: 0 when C explains the samples in every direction."""
    Li = np.linalg.inv(np.linalg.cholesky(C))
    return float(np.abs(np.linalg.eigvalsh(Li @ C_emp @ Li.T) - 1).max())


def right_samples(T: np.ndarray, cov: np.ndarray, rng) -> np.ndarray:
    """(N,4,4) T Exp(xi), xi ~ N(0, cov) in GTSAM order."""
    return T @ exp(rng.multivariate_normal(np.zeros(6), cov, N))


def ros_samples(T: np.ndarray, cov_ros: np.ndarray, rng) -> np.ndarray:
    """(N,4,4) poses perturbed as a ROS pose covariance says: (dt, dtheta) ~ N(0, cov_ros) in ROS
    order, both in the header (parent) frame: R' = Exp(dtheta) R, t' = t + dt."""
    d = rng.multivariate_normal(np.zeros(6), cov_ros, N)
    out = np.repeat(T[None], N, axis=0)
    out[:, :3, :3] = Rotation.from_rotvec(d[:, 3:]).as_matrix() @ T[:3, :3]
    out[:, :3, 3] += d[:, :3]
    return out


def empirical(T_nominal: np.ndarray, samples: np.ndarray) -> np.ndarray:
    """Covariance of Log(T_nominal^-1 sample): the right-perturbation covariance of the samples."""
    return np.cov(log(geometry.inv(T_nominal)[None] @ samples).T)


def test_adjoint_is_gtsams() -> None:
    T = pose([0.3, -0.4, 0.8], [10.0, -4.0, 1.0])
    np.testing.assert_allclose(ex.adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)
    xi = np.array([0.01, -0.02, 0.03, 0.1, 0.2, -0.3])
    np.testing.assert_allclose(T @ exp(xi[None])[0] @ geometry.inv(T), exp((ex.adjoint(T) @ xi)[None])[0], atol=1e-12)
    np.testing.assert_allclose(ex.adjoint(np.stack([T, np.eye(4)]))[1], np.eye(6))  # batched


def test_relative_covariance_from_ros_pose_covariances_matches_monte_carlo() -> None:
    """Catches: the absolute covariance used as the step's, ROS order kept, the header frame taken
    as the body, the two covariances summed without the adjoint, a full SE(3) adjoint for the
    parent-to-body change."""
    rng = np.random.default_rng(0)
    T_i = pose([0.3, -0.4, 0.8], [10.0, -4.0, 1.0])
    T_j = T_i @ pose([0.2, 0.1, 1.1], [6.0, 2.0, 0.3])  # a long, turning step: lever arms matter
    ros_i = spd([0.02, 0.2, 0.05, 0.004, 0.006, 0.012], rng)  # ROS order: x y z rx ry rz
    ros_j = spd([0.15, 0.03, 0.04, 0.01, 0.003, 0.005], rng)
    C_emp = empirical(geometry.inv(T_i) @ T_j, geometry.inv(ros_samples(T_i, ros_i, rng)) @ ros_samples(T_j, ros_j, rng))

    g_i, g_j = ros_covariance(ros_i.ravel()), ros_covariance(ros_j.ravel())  # GTSAM order, parent frame
    b_i, b_j = ex.body_covariance(np.stack([g_i, g_j]), np.stack([T_i, T_j]))
    assert mismatch(C_emp, ex.relative_covariance(T_i, b_i, T_j, b_j)) < TOL
    wrong = {
        "absolute as relative": b_j,
        "the old per-scan covariance (reordered only)": g_j,
        "summed without the adjoint": b_i + b_j,
        "header frame taken as body": ex.relative_covariance(T_i, g_i, T_j, g_j),
        "ROS order kept": ex.relative_covariance(T_i, ex.body_covariance(ros_i[None], T_i[None])[0],
                                                 T_j, ex.body_covariance(ros_j[None], T_j[None])[0]),
        "SE(3) adjoint to the body": ex.relative_covariance(T_i, ex.transport_covariance(g_i, geometry.inv(T_i)),
                                                            T_j, ex.transport_covariance(g_j, geometry.inv(T_j))),
    }
    for name, C in wrong.items():
        assert mismatch(C_emp, C) > 5 * TOL, name


def steps_and_covariances(rng, n: int = 6):
    steps = [pose(rng.uniform(-0.25, 0.25, 3), [0.6, 0.15, 0.05] + 0.1 * rng.standard_normal(3)) for _ in range(n)]
    covs = [spd([0.004, 0.003, 0.008, 0.03, 0.02, 0.01], rng) for _ in range(n)]
    return steps, covs


def compounded(steps, covs) -> np.ndarray:
    C = np.zeros((6, 6))
    for D, S in zip(steps, covs):
        C = ex.compound_covariance(C, D, S)
    return C


def test_compounded_steps_match_monte_carlo() -> None:
    """Catches: step covariances summed (no adjoint), or compounded with Ad(T) for Ad(T^-1)."""
    rng = np.random.default_rng(1)
    steps, covs = steps_and_covariances(rng)
    nominal, sampled = np.eye(4), np.repeat(np.eye(4)[None], N, axis=0)
    for D, S in zip(steps, covs):
        nominal, sampled = nominal @ D, sampled @ right_samples(D, S, rng)
    C_emp = empirical(nominal, sampled)
    assert mismatch(C_emp, compounded(steps, covs)) < TOL
    assert mismatch(C_emp, sum(covs)) > 5 * TOL
    wrong_side = np.zeros((6, 6))
    for D, S in zip(steps, covs):
        wrong_side = ex.transport_covariance(wrong_side, D) + S
    assert mismatch(C_emp, wrong_side) > 5 * TOL


def test_pipeline_compounds_step_covariances_into_the_keyframe_edge() -> None:
    """process_pose's covariances, compounded to the next keyframe, are the edge's noise (not their sum)."""
    rng = np.random.default_rng(2)
    steps, covs = steps_and_covariances(rng, 12)
    config = load_config(loop_closure={"enabled": False}, local_map={"kind": "scan"},
                         keyframes={"distance_m": 2.4, "angle_deg": 170.0})
    pipeline = SlamPipeline(config)
    points = rng.uniform(-10, 10, (200, 3))
    T = np.eye(4)
    pipeline.process_pose(0, Frame(0, points), 0.0, T, np.zeros((6, 6)))
    for k, (D, S) in enumerate(zip(steps, covs), start=1):
        T = T @ D
        pipeline.process_pose(k, Frame(k, points), 0.1 * k, T, S)
    pipeline.close()
    second = pipeline.keyframes[1].scan
    assert 2 <= second < len(steps)
    expected = compounded(steps[:second], covs[:second])
    info = pipeline._edges[0][3]
    np.testing.assert_allclose(np.linalg.inv(info), expected, rtol=1e-6, atol=1e-10)
    assert mismatch(expected, sum(covs[:second])) > 5 * TOL  # the sum would be a different edge


def test_extrinsic_moves_poses_and_covariance_to_the_lidar() -> None:
    """Catches: the base covariance kept as the LiDAR's, or moved with Ad(T_base_lidar) instead of its inverse."""
    rng = np.random.default_rng(3)
    T_base_lidar = pose([0.05, -0.1, 1.2], [1.2, -0.3, 0.8])
    T_world_base = pose([0.1, 0.2, -0.7], [5.0, 3.0, 0.2])
    cov_base = spd([0.01, 0.005, 0.02, 0.05, 0.1, 0.03], rng)
    C_emp = empirical(T_world_base @ T_base_lidar, right_samples(T_world_base, cov_base, rng) @ T_base_lidar)
    assert mismatch(C_emp, ex.transport_covariance(cov_base, geometry.inv(T_base_lidar))) < TOL
    assert mismatch(C_emp, cov_base) > 5 * TOL
    assert mismatch(C_emp, ex.transport_covariance(cov_base, T_base_lidar)) > 5 * TOL


def test_tf_chain_resolves_static_transforms() -> None:
    A, B = pose([0.1, 0.0, 0.5], [0.2, 0.0, 1.0]), pose([0.0, 0.3, -0.2], [0.5, 0.1, 0.0])
    C = pose([0.0, 0.0, 1.0], [9.0, 9.0, 9.0])
    edges = [("/base_link", "imu", A), ("velodyne", "imu", B), ("base_link", "camera", C)]  # velodyne -> imu: walked backwards
    T, way = tf_chain(edges, "base_link", "/velodyne")
    np.testing.assert_allclose(T, A @ geometry.inv(B), atol=1e-12)  # T_base_velodyne
    assert way == ["base_link", "imu", "velodyne"]
    np.testing.assert_allclose(tf_chain(edges, "velodyne", "base_link")[0], B @ geometry.inv(A), atol=1e-12)
    assert tf_chain(edges, "lidar", "lidar")[0].tolist() == np.eye(4).tolist()
    assert tf_chain(edges, "base_link", "lidar") is None


# --- Bags with /tf_static ----------------------------------------------------------------------

T_BASE_IMU = pose([0.0, 0.02, 0.3], [0.4, 0.0, 0.9])
T_LIDAR_IMU = pose([0.01, -0.03, -1.0], [-0.1, 0.2, -0.5])  # published lidar -> imu
T_BASE_LIDAR = T_BASE_IMU @ geometry.inv(T_LIDAR_IMU)


def ros_covs(n: int) -> np.ndarray:
    rng = np.random.default_rng(4)
    return np.stack([spd([0.02, 0.2, 0.05, 0.004, 0.006, 0.012], rng) * (1 + 0.2 * k) for k in range(n)])


def tf_static_msg(store, ros1: bool, edges) -> object:
    types = store.types
    stamped = []
    for parent, child, T in edges:
        x, y, z, qx, qy, qz, qw = geometry.to_xyz_quat(T) if T is not None else (0, 0, 0, 0, 0, 0, 0)
        tf = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
        stamped.append(types["geometry_msgs/msg/TransformStamped"](header=header(store, ros1, 99.0, parent),
                                                                  child_frame_id=child, transform=tf))
    return types["tf2_msgs/msg/TFMessage"](transforms=stamped)


def write_bag(tmp_path: Path, ros1: bool, scan_t: np.ndarray, covs: np.ndarray, child: str = "base_link",
              static=(("/base_link", "imu", T_BASE_IMU), ("lidar", "imu", T_LIDAR_IMU)), corrupt: int | None = None,
              clouds: tuple[str, ...] = ("/points",)) -> Path:
    """Clouds (frame "lidar") and Odometry of `child` (trajectory(), covariances covs in ROS order)
    at scan_t, /tf_static with `static` (none when empty); message `corrupt` of /odom is garbage."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import get_types_from_msg

        # noetic's store lacks tf2_msgs
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        path, serialize = tmp_path / "tf.bag", store.serialize_ros1
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer
        path, serialize = tmp_path / "tf2", store.serialize_cdr
        writer = Writer(path, version=9)
    cloud, odom, tf = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage"
    with writer:
        c_clouds = [writer.add_connection(t, cloud, typestore=store) for t in clouds]
        c_odom = writer.add_connection("/odom", odom, typestore=store)
        if static:
            c_tf = writer.add_connection("/tf_static", tf, typestore=store)
            writer.write(c_tf, int(99e9), serialize(tf_static_msg(store, ros1, static), tf))
        for k, (t, T, C) in enumerate(zip(scan_t, trajectory(scan_t), covs)):
            msg = make_cloud(store, np.ones((4, 3)), np.zeros(4, np.uint32), 0, ros1)
            msg.header = header(store, ros1, t, "lidar")
            for c in c_clouds:
                writer.write(c, int(round(t * 1e9)), serialize(msg, cloud))
            raw = b"\x01\x02" if k == corrupt else serialize(odometry_msg(store, ros1, t, T, C, child=child), odom)
            writer.write(c_odom, int(round(t * 1e9)) + 1, raw)
    return path


def expected_steps(T_world_base: np.ndarray, covs_ros: np.ndarray, T_base_lidar: np.ndarray) -> np.ndarray:
    """The step covariances, built with gtsam's AdjointMap: reorder, rotate to the body, move to the
    LiDAR, then Ad(T_b^-1 T_a) Sigma_a Ad^T + Sigma_b."""
    P = np.eye(6)[[3, 4, 5, 0, 1, 2]]  # GTSAM xi = P @ ROS xi
    lidar = []
    for T, C in zip(T_world_base, covs_ros):
        A = gtsam.Pose3(gtsam.Rot3(T[:3, :3].T), np.zeros(3)).AdjointMap()
        B = gtsam.Pose3(geometry.inv(T_base_lidar)).AdjointMap()
        lidar.append(B @ A @ P @ C @ P.T @ A.T @ B.T)
    T_l = T_world_base @ T_base_lidar
    out = [np.zeros((6, 6))]
    for a in range(len(T_l) - 1):
        Ad = gtsam.Pose3(geometry.inv(T_l[a + 1]) @ T_l[a]).AdjointMap()
        out.append(Ad @ lidar[a] @ Ad.T + lidar[a + 1])
    return np.stack(out)


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_bag_odometry_moved_to_the_lidar_by_tf_static(tmp_path: Path, ros1: bool, caplog) -> None:
    """Catches: the base_link odometry taken as the LiDAR's pose, a tf chain walked the wrong way
    (or a '/'-prefixed frame not matched), pose covariances passed on as step covariances."""
    scan_t = 100.0 + 0.1 * np.arange(8)
    covs = ros_covs(len(scan_t))
    path = write_bag(tmp_path, ros1, scan_t, covs)
    assert read_static_tf(path)[0] == "lidar"
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t)
    assert not caplog.records
    np.testing.assert_allclose(odo.extrinsic, T_BASE_LIDAR, atol=1e-9)
    assert_poses(odo.poses, trajectory(scan_t) @ T_BASE_LIDAR)
    np.testing.assert_allclose(odo.covariances, expected_steps(trajectory(scan_t), covs, T_BASE_LIDAR),
                               rtol=1e-6, atol=1e-12)


def test_bag_extrinsic_from_config_and_fallbacks(tmp_path: Path, caplog) -> None:
    scan_t = 100.0 + 0.1 * np.arange(6)
    covs = ros_covs(len(scan_t))
    given = load_config(odometry={"external": {"extrinsic": [0.5, 0.0, 1.5, 0.0, 0.0, np.pi / 2]}})
    T_given = given.odometry.external.T_base_lidar()
    np.testing.assert_allclose(T_given, [[0, -1, 0, 0.5], [1, 0, 0, 0], [0, 0, 1, 1.5], [0, 0, 0, 1]], atol=1e-12)
    path = write_bag(tmp_path, False, scan_t, covs)
    odo = ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t, extrinsic=T_given)  # wins over /tf_static
    assert_poses(odo.poses, trajectory(scan_t) @ T_given)
    np.testing.assert_allclose(odo.covariances, expected_steps(trajectory(scan_t), covs, T_given), rtol=1e-6, atol=1e-12)

    (tmp_path / "bare").mkdir()
    bare = write_bag(tmp_path / "bare", False, scan_t, covs, static=())
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(bare, "/odom", len(scan_t), scan_t)
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "no /tf_static chain from 'base_link' to the LiDAR's 'lidar'" in said[0] \
        and "taken as the LiDAR's pose" in said[0]
    assert_poses(odo.poses, trajectory(scan_t))

    caplog.clear()
    (tmp_path / "same").mkdir()
    same = write_bag(tmp_path / "same", False, scan_t, covs, child="lidar", static=())
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(same, "/odom", len(scan_t), scan_t)
    assert not caplog.records and np.array_equal(odo.extrinsic, np.eye(4))

    (tmp_path / "two").mkdir()
    two = write_bag(tmp_path / "two", False, scan_t, covs, clouds=("/front", "/rear"))
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(two, "/odom", len(scan_t), scan_t)  # which LiDAR? unknown: warned
    assert "the LiDAR's frame is unknown" in caplog.records[-1].getMessage()
    odo = ex.load_bag_odometry(two, "/odom", len(scan_t), scan_t, cloud_topic="/rear")
    np.testing.assert_allclose(odo.extrinsic, T_BASE_LIDAR, atol=1e-9)

    with pytest.raises(ConfigError, match="extrinsic needs 6"):
        load_config(odometry={"external": {"extrinsic": [1.0, 2.0, 3.0]}})
    with pytest.raises(ConfigError, match="extrinsic is not a rigid transform"):
        load_config(odometry={"external": {"extrinsic": [2.0] * 16}})
    with pytest.raises(ConfigError, match="extrinsic T_base_lidar is not finite"):
        ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t, extrinsic=np.full((4, 4), np.nan))


def test_read_bag_odometry_keeps_the_ros_covariance_reordered_in_the_parent_frame(tmp_path: Path) -> None:
    scan_t = 100.0 + 0.1 * np.arange(3)
    covs = ros_covs(3)
    odo = read_bag_odometry(write_bag(tmp_path, True, scan_t, covs), "/odom")
    assert odo.child_frame == "base_link" and odo.parent_frame == "odom"
    P = [3, 4, 5, 0, 1, 2]  # ROS x y z rx ry rz -> GTSAM rx ry rz x y z
    np.testing.assert_allclose(odo.covariances, covs[:, P][:, :, P])


@pytest.mark.parametrize("bad", ["not_psd", "asymmetric", "zeros"])
def test_unusable_covariances_are_ignored_with_one_warning(tmp_path: Path, bad: str, caplog) -> None:
    scan_t = 100.0 + 0.1 * np.arange(6)
    covs = ros_covs(len(scan_t))
    if bad == "not_psd":
        covs[3] = np.diag([1e-2, 1e-2, 1e-2, 1e-4, -1e-3, 1e-4])
    elif bad == "asymmetric":
        covs[2][0, 5] += 1e-2
    else:
        covs[:] = 0.0  # ROS: unknown
    path = write_bag(tmp_path, False, scan_t, covs)
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t)
    assert odo.covariances is None and odo.valid.all()
    said = [r.getMessage() for r in caplog.records]
    want = {"not_psd": "pose 4's covariance is not positive semi-definite",
            "asymmetric": "pose 3's covariance is not symmetric", "zeros": "no pose covariance is known"}[bad]
    assert len(said) == 1 and want in said[0] and str(path) in said[0], said


def test_steps_are_relative_to_the_previous_valid_scan() -> None:
    """A scan without odometry is skipped: the next step covariance starts at the scan before it."""
    T = trajectory(100.0 + 0.1 * np.arange(5))
    covs = ex.body_covariance(np.stack([ros_covariance(c.ravel()) for c in ros_covs(5)]), T)
    valid = np.array([True, True, False, True, True])
    out = ex.step_covariances(T, valid, covs)
    assert np.isnan(out[2]).all() and not out[0].any()
    np.testing.assert_allclose(out[3], ex.relative_covariance(T[1], covs[1], T[3], covs[3]))
    assert np.linalg.eigvalsh(out[[1, 3, 4]]).min() > 0


def test_bad_bag_inputs_raise_data_error_naming_the_bag(tmp_path: Path) -> None:
    scan_t = 100.0 + 0.1 * np.arange(4)
    covs = ros_covs(len(scan_t))
    (tmp_path / "a").mkdir()
    path = write_bag(tmp_path / "a", False, scan_t, covs, corrupt=2)
    with pytest.raises(DataError, match=r"tf2: topic /odom: cannot decode message 3"):
        read_bag_odometry(path, "/odom")
    (tmp_path / "b").mkdir()
    path = write_bag(tmp_path / "b", True, scan_t, covs, static=(("base_link", "lidar", None),))
    with pytest.raises(DataError, match=r"tf\.bag: /tf_static: transform base_link -> lidar has a zero"):
        ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t)
    with pytest.raises(DataError, match=r"tf\.bag: no PointCloud2 topic '/lidar'; PointCloud2 topics: /points"):
        ex.load_bag_odometry(path, "/odom", len(scan_t), scan_t, cloud_topic="/lidar")


def test_pose_stamped_odometry_names_no_frame(tmp_path: Path, caplog) -> None:
    """PoseStamped has no child frame: taken as the LiDAR's pose with one warning saying why."""
    scan_t = 100.0 + 0.1 * np.arange(5)
    path = write_odometry_bag(tmp_path, False, scan_t, scan_t, kind="pose")
    with caplog.at_level(logging.WARNING):
        odo = ex.load_bag_odometry(path, "/pose", len(scan_t), scan_t)
    said = [r.getMessage() for r in caplog.records]
    assert len(said) == 1 and "name no child frame" in said[0] and odo.covariances is None
