"""External odometry: pose files and bag topics matched to scans by index or timestamp, jumps reported."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_datasets import TR, make_cloud, write_bin, write_calib

from slam import geometry
from slam.datasets import get_dataset
from slam.odometry.external import load_bag_odometry, load_odometry
from slam.datasets.poses_io import write_kitti, write_tum
from slam.datasets.rosbag import read_bag_odometry
from slam.errors import DataError

AXIS = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])  # mostly yaw, some roll/pitch
R0 = Rotation.from_euler("xyz", [0.1, -0.2, 0.7]).as_matrix()


def trajectory(t: np.ndarray) -> np.ndarray:
    """Sensor poses at times t (s): turning at 0.5 rad/s about AXIS while moving at a constant
    velocity, so that SE(3) interpolation (geodesic rotation, linear translation) is exact."""
    t = np.asarray(t, dtype=float)
    rots = R0 @ Rotation.from_rotvec(np.outer(t - 100.0, 0.5 * AXIS)).as_matrix()
    return np.stack([geometry.make(R, [3.0, -1.0, 0.5] + (ti - 100.0) * np.array([8.0, 1.0, 0.2]))
                     for R, ti in zip(rots, t)])


def assert_poses(actual: np.ndarray, expected: np.ndarray, atol: float = 1e-6) -> None:
    """Every pose within atol in metres and in radians (rotvec, exact near zero unlike arccos)."""
    assert actual.shape == expected.shape
    E = geometry.inv(actual) @ expected
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = Rotation.from_matrix(geometry.orthonormalize(E)[:, :3, :3]).magnitude()
    assert trans.max() < atol and rot.max() < atol, (trans.max(), rot.max())


def test_index_round_trip_kitti_and_tum(tmp_path: Path) -> None:
    poses = trajectory(100.0 + 0.1 * np.arange(12))
    write_kitti(tmp_path / "odo.txt", poses)
    odo = load_odometry(tmp_path / "odo.txt", 12, 0.1 * np.arange(12))  # relative scan times, KITTI file
    assert odo.association == "index" and odo.valid.all() and odo.covariances is None and odo.jumps == []
    assert odo.source == str(tmp_path / "odo.txt") and odo.poses.shape == (12, 4, 4)
    assert_poses(odo.poses, poses, 1e-7)
    # A TUM file whose stamps do not overlap the scan times is matched by index too (with a warning).
    write_tum(tmp_path / "odo_tum.txt", 1e9 + 0.1 * np.arange(12), poses)
    odo = load_odometry(tmp_path / "odo_tum.txt", 12, 0.1 * np.arange(12))
    assert odo.association == "index"
    assert_poses(odo.poses, poses, 1e-7)


def test_count_mismatch_and_impossible_matches(tmp_path: Path) -> None:
    poses = trajectory(100.0 + 0.1 * np.arange(5))
    write_kitti(tmp_path / "k.txt", poses)
    with pytest.raises(DataError, match=r"k\.txt: 5 poses for 6 scans: matching by index.*give a TUM file"):
        load_odometry(tmp_path / "k.txt", 6, None)
    with pytest.raises(DataError, match=r"k\.txt: matching by timestamp needs a TUM file"):
        load_odometry(tmp_path / "k.txt", 5, 0.1 * np.arange(5), match="timestamp")
    write_tum(tmp_path / "t.txt", 1e9 + 0.1 * np.arange(5), poses)
    with pytest.raises(DataError, match=r"t\.txt: 5 poses for 6 scans.*do not overlap the scan times"):
        load_odometry(tmp_path / "t.txt", 6, 0.1 * np.arange(6))
    with pytest.raises(DataError, match=r"t\.txt: odometry stamps .* do not overlap the scan times"):
        load_odometry(tmp_path / "t.txt", 5, 0.1 * np.arange(5), match="timestamp")
    with pytest.raises(DataError, match=r"t\.txt: matching by timestamp needs scan times"):
        load_odometry(tmp_path / "t.txt", 5, None, match="timestamp")


def test_timestamp_matching_at_another_rate(tmp_path: Path) -> None:
    odo_t = 99.0 + np.arange(0, 4.01, 1 / 7)  # 7 Hz odometry over [99, 103] s
    write_tum(tmp_path / "odo.txt", odo_t, trajectory(odo_t))
    scan_t = 98.55 + 0.1 * np.arange(50)  # 10 Hz scans over [98.55, 103.45] s
    odo = load_odometry(tmp_path / "odo.txt", 50, scan_t)
    assert odo.association == "timestamp" and odo.jumps == []
    inside = (scan_t >= odo_t[0]) & (scan_t <= odo_t[-1])
    assert inside.sum() == 40 and not inside.all()
    np.testing.assert_array_equal(odo.valid, inside)
    assert_poses(odo.poses[inside], trajectory(scan_t[inside]))
    assert np.isnan(odo.poses[~inside]).all()


def test_gap_larger_than_max_gap_invalidates(tmp_path: Path) -> None:
    odo_t = np.round(100.0 + 0.05 * np.arange(61), 9)
    keep = (odo_t <= 101.0) | (odo_t >= 101.8)  # no samples in (101.0, 101.8): a 0.8 s hole
    write_tum(tmp_path / "odo.txt", odo_t[keep], trajectory(odo_t[keep]))
    scan_t = np.round(100.0 + 0.1 * np.arange(31), 9)
    odo = load_odometry(tmp_path / "odo.txt", 31, scan_t)
    in_gap = (scan_t > 101.0 + 1e-6) & (scan_t < 101.8 - 1e-6)
    assert in_gap.sum() == 7
    np.testing.assert_array_equal(odo.valid, ~in_gap)  # scans at 101.0 and 101.8 sit on samples
    assert_poses(odo.poses[odo.valid], trajectory(scan_t[odo.valid]))
    assert odo.jumps == []  # the step across the gap spans 0.8 s of scan time: not a jump
    assert load_odometry(tmp_path / "odo.txt", 31, scan_t, max_gap_s=1.0).valid.all()


def test_backwards_or_repeated_stamps_name_the_line(tmp_path: Path) -> None:
    poses = trajectory(100.0 + 0.1 * np.arange(6))
    rows = [f"{t:.3f} " + " ".join(f"{v:.9f}" for v in geometry.to_xyz_quat(T)) for t, T in
            zip([0.0, 0.1, 0.2, 0.3, 0.3, 0.5], poses)]
    path = tmp_path / "odo.txt"
    path.write_text("# t x y z qx qy qz qw\n\n" + "\n".join(rows[:3]) + "\n# pause\n" + "\n".join(rows[3:]) + "\n")
    with pytest.raises(DataError, match=r"odo\.txt: line 8 \(pose 5\): stamp 0\.3.* is not after the previous"):
        load_odometry(path, 6, 0.1 * np.arange(6))
    # Matching by index accepts a repeat but not a stamp that goes back.
    assert load_odometry(path, 6, None).association == "index"
    path.write_text(path.read_text().replace("0.500 ", "0.250 "))
    with pytest.raises(DataError, match=r"line 9 \(pose 6\): stamp 0\.25.* is before the previous"):
        load_odometry(path, 6, None, match="index")


def test_planted_jump_is_reported_at_its_scan(tmp_path: Path, caplog) -> None:
    scan_t = 100.0 + 0.1 * np.arange(40)
    poses = trajectory(scan_t)
    poses[20:, 0, 3] += 15.0  # +15 m between scans 19 and 20
    poses[30:] = poses[30:] @ geometry.make(geometry.rot_z(np.pi / 2))  # +90 deg between 29 and 30
    write_kitti(tmp_path / "odo.txt", poses)
    with caplog.at_level(logging.WARNING, logger="slam.odometry.external"):
        odo = load_odometry(tmp_path / "odo.txt", 40, scan_t - 100.0)
    assert [j.scan for j in odo.jumps] == [20, 30]
    step, turn = odo.jumps
    assert step.translation_m > 15.0 and step.dt_s == pytest.approx(0.1) and step.reason.startswith("step of")
    assert "turn" not in step.reason and turn.rotation_deg > 85.0 and turn.reason.startswith("turn of")
    assert sum("odometry jump at scan" in r.message and "odo.txt" in r.message for r in caplog.records) == 2
    # Without scan times 0.1 s a scan is assumed and dt_s is None.
    odo = load_odometry(tmp_path / "odo.txt", 40, None)
    assert [j.scan for j in odo.jumps] == [20, 30] and odo.jumps[0].dt_s is None


def kitti_sequence(tmp_path: Path, times: np.ndarray) -> Path:
    seq = tmp_path / "sequences" / "00"
    for i in range(len(times)):
        write_bin(seq / "velodyne" / f"{i:06d}.bin", np.ones((2, 3)))
    write_calib(seq / "calib.txt", TR)
    (seq / "times.txt").write_text("".join(f"{t:.6f}\n" for t in times))
    return seq


def test_kitti_from_gt_frame_and_camera_frame_odometry(tmp_path: Path) -> None:
    scan_t = 0.1 * np.arange(20)
    ds = get_dataset("kitti", kitti_sequence(tmp_path, scan_t))
    T = trajectory(100.0 + scan_t)
    np.testing.assert_allclose(ds.from_gt_frame(ds.to_gt_frame(T)), T, atol=1e-12)
    np.testing.assert_allclose(ds.from_gt_frame(T), geometry.inv(TR) @ T @ TR, atol=1e-12)
    # A TUM file of camera poses at 7 Hz, brought into the Velodyne frame before interpolation.
    odo_t = np.arange(0, 2.01, 1 / 7)
    write_tum(tmp_path / "cam.txt", odo_t, ds.to_gt_frame(trajectory(100.0 + odo_t)))
    odo = load_odometry(tmp_path / "cam.txt", len(ds), ds.stamps(), to_sensor=ds.from_gt_frame)
    assert odo.association == "timestamp" and odo.valid.all()
    assert_poses(odo.poses, T)
    folder = get_dataset("folder", tmp_path / "sequences" / "00" / "velodyne")
    np.testing.assert_array_equal(folder.from_gt_frame(T), T)


def pose_msg(store, T: np.ndarray):
    types = store.types
    x, y, z, qx, qy, qz, qw = geometry.to_xyz_quat(T)
    return types["geometry_msgs/msg/Pose"](position=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                                           orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))


def odometry_msg(store, ros1: bool, stamp: float, T: np.ndarray, cov: np.ndarray, child: str = "base_link"):
    types = store.types
    pose = pose_msg(store, T)
    zero = types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = types["geometry_msgs/msg/TwistWithCovariance"](
        twist=types["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36))
    return types["nav_msgs/msg/Odometry"](
        header=header(store, ros1, stamp, "odom"), child_frame_id=child,
        pose=types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov.ravel()), twist=twist)


def header(store, ros1: bool, stamp: float, frame: str):
    sec = int(np.floor(stamp))
    time = store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((stamp - sec) * 1e9)))
    return store.types["std_msgs/msg/Header"](stamp=time, frame_id=frame, **({"seq": 0} if ros1 else {}))


def tf_msg(store, stamp: float, T: np.ndarray):
    """odom -> base_link = T, plus a constant base_link -> lidar that must not be taken."""
    types = store.types

    def stamped(parent: str, child: str, pose: np.ndarray):
        x, y, z, qx, qy, qz, qw = geometry.to_xyz_quat(pose)
        tf = types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
        return types["geometry_msgs/msg/TransformStamped"](header=header(store, False, stamp, parent),
                                                          child_frame_id=child, transform=tf)
    return types["tf2_msgs/msg/TFMessage"](transforms=[stamped("odom", "base_link", T),
                                                       stamped("base_link", "lidar", geometry.make(t=[1, 0, 2]))])


# ROS order x y z rx ry rz: distinct variances and one x-rz cross term.
ROS_COV = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 1e-3
ROS_COV[0, 5] = ROS_COV[5, 0] = 0.5e-3


def write_odometry_bag(tmp_path: Path, ros1: bool, scan_t: np.ndarray, odo_t: np.ndarray, kind: str = "odom",
                       record_t: np.ndarray | None = None) -> Path:
    """Clouds on /points at scan_t, and trajectory() at odo_t on /odom (kind "odom": Odometry), /tf
    ("tf": TFMessage) or /pose ("pose": PoseStamped), recorded at their stamps or at record_t."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer
        path, serialize = tmp_path / "odo.bag", store.serialize_ros1
        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer
        path, serialize = tmp_path / "odo2", store.serialize_cdr
        writer = Writer(path, version=9)
    cloud_type = "sensor_msgs/msg/PointCloud2"
    topic, odo_type = {"odom": ("/odom", "nav_msgs/msg/Odometry"), "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
                       "pose": ("/pose", "geometry_msgs/msg/PoseStamped")}[kind]
    messages = []
    for t in scan_t:
        msg = make_cloud(store, np.ones((4, 3)), np.zeros(4, np.uint32), 0, ros1)
        msg.header = header(store, ros1, t, "lidar")
        messages.append((t, 0, serialize(msg, cloud_type)))
    for t, rec, T in zip(odo_t, odo_t if record_t is None else record_t, trajectory(odo_t)):
        if kind == "pose":
            msg = store.types[odo_type](header=header(store, ros1, t, "map"), pose=pose_msg(store, T))
        else:
            msg = odometry_msg(store, ros1, t, T, ROS_COV) if kind == "odom" else tf_msg(store, t, T)
        messages.append((rec, 1, serialize(msg, odo_type)))
    with writer:
        conns = [writer.add_connection("/points", cloud_type, typestore=store),
                 writer.add_connection(topic, odo_type, typestore=store)]
        for t, which, raw in sorted(messages, key=lambda m: (m[0], m[1])):
            writer.write(conns[which], int(round(t * 1e9)), raw)
    return path


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_bag_odometry_interpolated_at_cloud_stamps(tmp_path: Path, ros1: bool) -> None:
    scan_t = 100.0 + 0.1 * np.arange(20)
    odo_t = 99.95 + np.arange(0, 2.1, 1 / 15)  # 15 Hz, from before the first cloud to past the last
    path = write_odometry_bag(tmp_path, ros1, scan_t, odo_t)
    ds = get_dataset("rosbag", path, topic="/points")
    odo = load_bag_odometry(path, "/odom", len(ds), ds.stamps())
    assert odo.association == "timestamp" and odo.valid.all() and odo.jumps == []
    assert odo.source == f"{path}:/odom"
    assert_poses(odo.poses, trajectory(scan_t))
    # Step covariances (body frame, GTSAM order; tests/test_external_covariance.py checks the values):
    # zeros at the first scan, positive definite after.
    assert odo.covariances.shape == (20, 6, 6) and not odo.covariances[0].any()
    assert np.linalg.eigvalsh(odo.covariances[1:]).min() > 0
    # The messages' covariances as read: GTSAM order, rotation (ROS rx ry rz = 4, 5, 6) first, then x y z.
    raw = read_bag_odometry(path, "/odom").covariances[7]
    np.testing.assert_allclose(np.diag(raw), [4e-3, 5e-3, 6e-3, 1e-3, 2e-3, 3e-3])
    assert raw[3, 2] == raw[2, 3] == pytest.approx(0.5e-3)  # x-rz
    assert np.count_nonzero(raw) == 8
    with pytest.raises(DataError, match=r"no topic '/odometry'; odometry topics: /odom \(nav_msgs/msg/Odometry\)"):
        read_bag_odometry(path, "/odometry")
    with pytest.raises(DataError, match=r"topic /points is sensor_msgs/msg/PointCloud2, not one of"):
        read_bag_odometry(path, "/points")
    with pytest.raises(DataError, match=r"topic /odom: no pose with child frame 'imu'; child frames seen: base_link"):
        read_bag_odometry(path, "/odom", child_frame="imu")
    ds.close()


def test_bag_tf_odometry(tmp_path: Path) -> None:
    scan_t = 100.0 + 0.1 * np.arange(20)
    odo_t = 99.9 + np.arange(0, 2.0, 1 / 7)  # 7 Hz; ends before the last two clouds
    path = write_odometry_bag(tmp_path, False, scan_t, odo_t, kind="tf")
    ds = get_dataset("rosbag", path)
    odo = load_bag_odometry(path, "/tf", len(ds), ds.stamps(), child_frame="base_link")
    inside = scan_t <= odo_t[-1]
    assert inside.sum() == 18 and odo.covariances is None
    np.testing.assert_array_equal(odo.valid, inside)
    assert_poses(odo.poses[inside], trajectory(scan_t[inside]))
    with pytest.raises(DataError, match=r"odo2: topic /tf: a tf topic needs child_frame.*seen: base_link, lidar"):
        read_bag_odometry(path, "/tf")
    ds.close()


def test_bag_odometry_backwards_and_repeats(tmp_path: Path) -> None:
    odo_t = np.array([100.0, 100.1, 100.1, 100.2, 100.15, 100.3])
    path = write_odometry_bag(tmp_path, False, np.array([100.0]), odo_t, record_t=100.0 + 0.1 * np.arange(6))
    # The repeat at 100.1 (same pose) is dropped; 100.15 after 100.2 is an error naming bag and topic.
    with pytest.raises(DataError, match=r"odo2: topic /odom: pose 5 at 100\.15.* is not after pose 4 at 100\.2"):
        read_bag_odometry(path, "/odom")


def test_bag_pose_stamped_odometry(tmp_path: Path) -> None:
    scan_t = 100.0 + 0.1 * np.arange(10)
    odo_t = 99.98 + 0.13 * np.arange(9)
    path = write_odometry_bag(tmp_path, True, scan_t, odo_t, kind="pose")
    odo = load_bag_odometry(path, "/pose", 10, scan_t)
    assert odo.valid.all() and odo.covariances is None and odo.source == f"{path}:/pose"
    assert_poses(odo.poses, trajectory(scan_t))
    with pytest.raises(DataError, match=r"odo\.bag: topic /pose: matching bag odometry needs scan times"):
        load_bag_odometry(path, "/pose", 10, None)


def test_cli_run_takes_odometry_from_the_bag(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from slam.cli.main import app

    scan_t = 100.0 + 0.1 * np.arange(12)
    path = write_odometry_bag(tmp_path, False, scan_t, 99.95 + np.arange(0, 1.4, 1 / 15))
    out = tmp_path / "results"
    res = CliRunner().invoke(app, ["run", str(path), "-d", "rosbag", "--topic", "/points", "--odometry-topic", "/odom",
                                   "--output", str(out), "--no-progress"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["odometry"]["association"] == "timestamp" and metrics["odometry"]["scans_without_pose"] == 0
    T = trajectory(scan_t)
    expected = np.linalg.inv(T[0]) @ T  # the run's world is the first scan's sensor frame
    written = np.loadtxt(out / "odometry_kitti.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(written, expected[:, :3], atol=1e-6)
