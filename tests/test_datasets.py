"""Dataset readers on tiny files written in their real formats (tmp_path), plus real KITTI 00 scans."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from slam import geometry
from slam.datasets import available, get_dataset
from slam.datasets.base import Dataset
from slam.datasets.poses_io import read_kitti_poses, read_tum_poses, write_kitti, write_tum
from slam.errors import BadScanError, ConfigError, DataError

RNG = np.random.default_rng(7)
# A non-trivial Tr (Velodyne -> camera): KITTI-like axis swap plus an offset.
TR = geometry.make(np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]) @ geometry.rot_z(0.1),
                   np.array([-0.01, -0.05, -0.3]))


def random_poses(n: int) -> np.ndarray:
    return np.stack([geometry.make(geometry.rot_z(0.3 * i), RNG.normal(size=3) * 5) for i in range(n)])


def write_bin(path: Path, xyz: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.hstack([xyz, np.ones((len(xyz), 1))]).astype(np.float32).tofile(path)


def write_calib(path: Path, Tr: np.ndarray) -> None:
    rows = " ".join(f"{v:.12e}" for v in Tr[:3, :4].ravel())
    path.write_text(f"P0: {' '.join(['0'] * 12)}\nTr: {rows}\n")


@pytest.fixture
def kitti_root(tmp_path: Path) -> tuple[Path, list[np.ndarray], list[np.ndarray], np.ndarray]:
    """DATA/sequences/07 with 3 scans, labels, calib, times and DATA/poses/07.txt (camera frame)."""
    seq = tmp_path / "sequences" / "07"
    scans = [RNG.normal(size=(50 + 10 * i, 3)).astype(np.float32).astype(np.float64) * 10 for i in range(3)]
    labels = [RNG.integers(0, 260, size=len(s)).astype(np.uint32) for s in scans]
    for i, (xyz, lab) in enumerate(zip(scans, labels)):
        write_bin(seq / "velodyne" / f"{i:06d}.bin", xyz)
        (seq / "labels").mkdir(exist_ok=True)
        ((lab | (np.uint32(i + 1) << np.uint32(16)))).astype("<u4").tofile(seq / "labels" / f"{i:06d}.label")
    write_calib(seq / "calib.txt", TR)
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    T_cam = random_poses(3)
    (tmp_path / "poses").mkdir()
    write_kitti(tmp_path / "poses" / "07.txt", T_cam)
    return tmp_path, scans, labels, T_cam


def test_registry() -> None:
    assert available() == ["folder", "kitti", "nclt", "rosbag"]
    with pytest.raises(ConfigError, match="available: folder, kitti, nclt, rosbag"):
        get_dataset("nope", Path("."))


def test_kitti_points_labels_and_gt_frames(kitti_root) -> None:
    root, scans, labels, T_cam = kitti_root
    ds = get_dataset("kitti", root, sequence="7")
    assert isinstance(ds, Dataset) and len(ds) == 3 and ds.name == "kitti_07"
    for i in range(3):
        frame = ds[i]
        np.testing.assert_allclose(frame.points, scans[i])
        assert frame.points.dtype == np.float64 and frame.labels.dtype == np.uint32
        np.testing.assert_array_equal(frame.labels, labels[i])  # upper 16 bits (instance) stripped
        assert frame.timestamps is None and frame.stamp == pytest.approx(0.1 * i)
    np.testing.assert_allclose(ds.stamps(), [0.0, 0.1, 0.2])
    np.testing.assert_allclose(ds.gt_poses, geometry.inv(TR) @ T_cam @ TR, atol=1e-9)
    np.testing.assert_allclose(ds.to_gt_frame(ds.gt_poses), T_cam, atol=1e-9)
    # The sequence folder itself works too, and finds SemanticKITTI's poses.txt beside velodyne/.
    seq = root / "sequences" / "07"
    (root / "poses" / "07.txt").rename(seq / "poses.txt")
    direct = get_dataset("kitti", seq)
    np.testing.assert_allclose(direct.to_gt_frame(direct.gt_poses), T_cam, atol=1e-9)


def test_kitti_errors(kitti_root) -> None:
    root, scans, _, _ = kitti_root
    seq = root / "sequences" / "07"
    with pytest.raises(DataError, match=r"sequences found: 07"):
        get_dataset("kitti", root, sequence="03")
    with pytest.raises(ConfigError, match="topic"):
        get_dataset("kitti", root, sequence="07", topic="/points")
    # Label count mismatch.
    np.zeros(len(scans[1]) + 1, dtype="<u4").tofile(seq / "labels" / "000001.label")
    ds = get_dataset("kitti", root, sequence="07")
    with pytest.raises(BadScanError, match="000001.label"):
        ds[1]
    # Truncated scan names the file and its size.
    path = seq / "velodyne" / "000002.bin"
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(BadScanError, match=r"000002\.bin.*size \d+ bytes"):
        ds[2]
    # Pose count mismatch, then calibration problems.
    (root / "poses" / "07.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DataError, match="1 poses for 3 scans"):
        get_dataset("kitti", root, sequence="07")
    (root / "poses" / "07.txt").unlink()
    assert get_dataset("kitti", root, sequence="07").gt_poses is None
    (seq / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DataError, match="no 'Tr:' line"):
        get_dataset("kitti", root, sequence="07")
    (seq / "calib.txt").write_text("Tr: 1 2 3\n")
    with pytest.raises(DataError, match="12 finite numbers"):
        get_dataset("kitti", root, sequence="07")
    (seq / "calib.txt").unlink()
    with pytest.raises(DataError, match="calib.txt"):
        get_dataset("kitti", root, sequence="07")


def test_bad_points_dropped_and_empty_scan(tmp_path: Path) -> None:
    xyz = RNG.normal(size=(6, 3))
    xyz[1, 0], xyz[3, 2], xyz[4, 1] = np.nan, np.inf, 1e7
    write_bin(tmp_path / "a.bin", xyz)
    (tmp_path / "b.bin").write_bytes(b"")
    ds = get_dataset("folder", tmp_path)
    np.testing.assert_allclose(ds[0].points, xyz[[0, 2, 5]].astype(np.float32))
    with pytest.raises(BadScanError, match="b.bin"):
        ds[1]


def test_kitti_labels_follow_the_nan_mask(kitti_root) -> None:
    root, scans, labels, _ = kitti_root
    xyz = scans[0].copy()
    xyz[[2, 5]] = np.nan
    write_bin(root / "sequences" / "07" / "velodyne" / "000000.bin", xyz)
    frame = get_dataset("kitti", root, sequence="07")[0]
    keep = np.ones(len(xyz), bool)
    keep[[2, 5]] = False
    np.testing.assert_array_equal(frame.labels, labels[0][keep])
    assert len(frame.points) == len(xyz) - 2


def test_kitti_correction_matches_kiss_icp(kitti_root) -> None:
    from kiss_icp.pybind import kiss_icp_pybind

    from slam.datasets.kitti import correct_scan

    pts = kitti_root[1][0]
    expected = np.asarray(kiss_icp_pybind._correct_kitti_scan(kiss_icp_pybind._Vector3dVector(pts)))
    np.testing.assert_allclose(correct_scan(pts), expected, atol=1e-12)


def test_nclt_decoding_and_groundtruth(tmp_path: Path) -> None:
    seq = tmp_path / "2012-01-08"
    (seq / "velodyne_sync").mkdir(parents=True)
    raw = np.array([[20000, 30000, 40000, 7, 3], [0, 65535, 20000, 1, 31]])
    dtype = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")])
    utimes = [1_000_000, 1_100_000, 1_200_000, 9_000_000]
    for u in utimes:
        np.array([tuple(r) for r in raw], dtype=dtype).tofile(seq / "velodyne_sync" / f"{u}.bin")
    # Ground truth: NaN row first (as NCLT has), yaw and x varying linearly in time.
    rows = ["900000,nan,nan,nan,nan,nan,nan"] + [
        f"{u},{u * 1e-6:.6f},2.0,-1.0,0.0,0.0,{u * 1e-6:.6f}" for u in range(950_000, 1_300_000, 50_000)]
    (tmp_path / "ground_truth").mkdir()
    (tmp_path / "ground_truth" / "groundtruth_2012-01-08.csv").write_text("\n".join(rows) + "\n")
    ds = get_dataset("nclt", tmp_path, sequence="2012-01-08")
    assert len(ds) == 3  # the scan at 9 s lies outside the ground truth and is dropped
    body = raw[:, :3] * 0.005 - 100.0  # x 0, y 50, z 100 and -100, 227.675, 0
    np.testing.assert_allclose(ds[0].points, body * [1, -1, -1])
    np.testing.assert_allclose(ds.stamps(), [1.0, 1.1, 1.2])
    T_body = ds.to_gt_frame(ds.gt_poses)
    np.testing.assert_allclose(T_body[:, :3, 3], [[1.0, 2, -1], [1.1, 2, -1], [1.2, 2, -1]], atol=1e-9)
    np.testing.assert_allclose([geometry.yaw_of(T) for T in T_body], [1.0, 1.1, 1.2], atol=1e-9)
    assert ds.gt_poses[0][2, 2] == pytest.approx(1.0)  # z-up sensor frame keeps z up at zero roll
    (seq / "velodyne_sync" / "1100000.bin").write_bytes(b"\x00" * 12)
    with pytest.raises(BadScanError, match=r"1100000\.bin.*multiple of 8"):
        ds[1]
    with pytest.raises(DataError, match="sequences found: 2012-01-08"):
        get_dataset("nclt", tmp_path, sequence="2013-04-05")


def make_cloud(typestore, points: np.ndarray, times: np.ndarray, stamp_s: int, ros1: bool):
    """PointCloud2 with padding: x,y,z float32 at 0,4,8, intensity at 16, t uint32 at 20, step 32, 2 rows."""
    types = typestore.types
    n = len(points)
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "t"], "formats": ["<f4"] * 4 + ["<u4"],
                      "offsets": [0, 4, 8, 16, 20], "itemsize": 32})
    cloud = np.zeros(n, dtype=dtype)
    cloud["x"], cloud["y"], cloud["z"], cloud["t"] = points[:, 0], points[:, 1], points[:, 2], times
    width, pad = n // 2, 8  # two rows, each padded by 8 bytes
    rows = cloud.view(np.uint8).reshape(2, width * 32)
    data = np.hstack([rows, np.zeros((2, pad), np.uint8)]).reshape(-1)
    PF = types["sensor_msgs/msg/PointField"]
    fields = [PF(name=k, offset=o, datatype=d, count=1) for k, o, d in
              (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6))]
    stamp = types["builtin_interfaces/msg/Time"](sec=stamp_s, nanosec=500_000_000)
    header_kw = {"seq": 0} if ros1 else {}
    header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="lidar", **header_kw)
    return types["sensor_msgs/msg/PointCloud2"](header=header, height=2, width=width, fields=fields,
                                                is_bigendian=False, point_step=32, row_step=width * 32 + pad,
                                                data=data, is_dense=False)


def write_bag(tmp_path: Path, ros1: bool, clouds: list[np.ndarray], times: np.ndarray,
              cloud_topics: tuple[str, ...] = ("/points",)) -> Path:
    """A ROS 1 .bag or ROS 2 bag folder: clouds on each of cloud_topics plus a String topic."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer
        path = tmp_path / "run.bag"
        writer, serialize = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        path = tmp_path / "run2"
        writer, serialize = Writer(path, version=9), store.serialize_cdr
    string = store.types["std_msgs/msg/String"]
    with writer:
        conns = [writer.add_connection(t, "sensor_msgs/msg/PointCloud2", typestore=store) for t in cloud_topics]
        other = writer.add_connection("/status", "std_msgs/msg/String", typestore=store)
        for i, pts in enumerate(clouds):
            raw = serialize(make_cloud(store, pts, times, 100 + i, ros1), "sensor_msgs/msg/PointCloud2")
            for conn in conns:
                writer.write(conn, 5_000_000_000 + i, raw)
            writer.write(other, 5_000_000_000 + i, serialize(string(data="x"), "std_msgs/msg/String"))
    return path


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "ros2"])
def test_rosbag_pointcloud2(tmp_path: Path, ros1: bool) -> None:
    clouds = [RNG.normal(size=(8, 3)).astype(np.float32) for _ in range(3)]
    clouds[1][3] = np.nan
    times = np.array([0, 10, 20, 30, 40, 50, 60, 80], dtype=np.uint32) * 1000
    path = write_bag(tmp_path, ros1, clouds, times)
    ds = get_dataset("rosbag", path)  # the only PointCloud2 topic is picked
    assert len(ds) == 3 and ds.gt_poses is None and ds.topic == "/points"
    for i in (2, 0, 1):  # random access
        frame = ds[i]
        keep = np.isfinite(clouds[i]).all(axis=1)
        np.testing.assert_allclose(frame.points, clouds[i][keep])
        np.testing.assert_allclose(frame.timestamps, (times / 80000.0)[keep])
        assert frame.stamp == pytest.approx(100.5 + i)
    np.testing.assert_allclose(ds.stamps(), [100.5, 101.5, 102.5])
    with pytest.raises(DataError, match=r"run.*'/lidar'.*PointCloud2 topics: /points"):
        get_dataset("rosbag", path, topic="/lidar")
    ds.close()


def test_rosbag_several_topics(tmp_path: Path) -> None:
    clouds = [RNG.normal(size=(4, 3)).astype(np.float32) for _ in range(2)]
    path = write_bag(tmp_path, False, clouds, np.arange(4, dtype=np.uint32), ("/front", "/rear"))
    with pytest.raises(DataError, match=r"run2.*choose a topic; PointCloud2 topics: /front, /rear"):
        get_dataset("rosbag", path)
    ds = get_dataset("rosbag", path / "run2.db3", topic="/rear")  # a file inside the bag folder works
    np.testing.assert_allclose(ds[1].points, clouds[1])
    with pytest.raises(DataError, match="bag not found"):
        get_dataset("rosbag", tmp_path / "missing.bag")


def test_folder_bin_pcd_ply(tmp_path: Path) -> None:
    import open3d as o3d

    clouds = [RNG.normal(size=(20 + i, 3)).astype(np.float32) for i in range(3)]
    write_bin(tmp_path / "scan10.bin", clouds[2])
    for name, pts in (("scan2.pcd", clouds[0]), ("scan9.ply", clouds[1])):
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
        pc.point["t"] = o3d.core.Tensor(np.linspace(5.0, 6.0, len(pts), dtype=np.float32)[:, None])
        o3d.t.io.write_point_cloud(str(tmp_path / name), pc)
    ds = get_dataset("folder", tmp_path)
    assert [p.name for p in ds.scan_files] == ["scan2.pcd", "scan9.ply", "scan10.bin"]
    for i in range(3):
        np.testing.assert_allclose(ds[i].points, clouds[i])
    np.testing.assert_allclose(ds[0].timestamps, np.linspace(0, 1, 20), atol=1e-6)
    assert ds[2].timestamps is None and ds.stamps() is None
    # Corrupt and truncated files name the file.
    (tmp_path / "scan11.pcd").write_text("garbage\n")
    ply = (tmp_path / "scan9.ply").read_bytes()
    (tmp_path / "scan12.ply").write_bytes(ply[:-10])
    ds = get_dataset("folder", tmp_path)
    with pytest.raises(BadScanError, match="scan11.pcd"):
        ds[3]
    with pytest.raises(BadScanError, match="scan12.ply.*truncated"):
        ds[4]


def test_folder_stamps_from_times_txt_in_or_beside_the_scans(tmp_path: Path) -> None:
    # a keyframe folder as SC-A-LOAM / FAST_LIO_SLAM save it: DIR/Scans/*.bin, DIR/times.txt
    scans = tmp_path / "Scans"
    scans.mkdir()
    for i in range(3):
        write_bin(scans / f"{i:06d}.bin", RNG.normal(size=(30, 3)).astype(np.float32))
    assert get_dataset("folder", scans).stamps() is None
    (tmp_path / "times.txt").write_text("1577836980.0991046\n1577836987.3982084\n1577836987.7998054\n")
    ds = get_dataset("folder", scans)
    np.testing.assert_allclose(ds.stamps(), [1577836980.0991046, 1577836987.3982084, 1577836987.7998054])
    assert ds.stamps_source == tmp_path / "times.txt"
    (scans / "times.txt").write_text("0\n0.5\n1\n")  # one inside the scan folder wins
    np.testing.assert_allclose(get_dataset("folder", scans).stamps(), [0, 0.5, 1])
    (scans / "times.txt").write_text("0\n0.5\n")
    with pytest.raises(DataError, match="times.txt.*2 times for 3 scans"):
        get_dataset("folder", scans)


def test_folder_empty(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DataError, match="no scans"):
        get_dataset("folder", tmp_path)


def test_pose_files_round_trip_and_errors(tmp_path: Path) -> None:
    poses = random_poses(4)
    write_kitti(tmp_path / "k.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "k.txt"), poses, atol=1e-8)
    write_tum(tmp_path / "t.txt", np.arange(4) * 0.1, poses)
    stamps, back = read_tum_poses(tmp_path / "t.txt")
    np.testing.assert_allclose(stamps, np.arange(4) * 0.1)
    np.testing.assert_allclose(back, poses, atol=1e-8)
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"bad\.txt: line 2: 11 columns, expected 12"):
        read_kitti_poses(tmp_path / "bad.txt")
    (tmp_path / "bad2.txt").write_text("# t x y z qx qy qz qw\n0 1 2 3 0 0 0 one\n")
    with pytest.raises(DataError, match=r"bad2\.txt: line 2: non-numeric"):
        read_tum_poses(tmp_path / "bad2.txt")


def test_real_kitti00_scans(real_kitti00: Path) -> None:
    tmp_path = real_kitti00
    ds = get_dataset("kitti", tmp_path, sequence="00")
    assert len(ds) == 7
    counts = [len(ds[i].points) for i in range(7)]
    assert counts == [124668, 124605, 124478, 124167, 123969, 123924, 121023]
    assert 50.0 < np.linalg.norm(ds[0].points, axis=1).max() < 130.0  # HDL-64E range, metres
    # Frame 15 in the Velodyne frame: the car drives forward (+x), roughly level.
    T = geometry.inv(ds.gt_poses[0]) @ ds.gt_poses[6]
    assert T[0, 3] > 5.0 and abs(T[2, 3]) < 0.5
    np.testing.assert_allclose(ds.to_gt_frame(ds.gt_poses), read_kitti_poses(tmp_path / "poses" / "00.txt"), atol=1e-9)


def test_kitti_declares_no_motion_distortion_not_even_from_world_json(tmp_path: Path) -> None:
    # whether KITTI scans are deskewed is decided from the scans (tests/test_deskew_decision.py):
    # a simulator's world.json, which no real dataset has, says nothing to the reader
    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    np.ones((10, 4), np.float32).tofile(seq / "velodyne" / "000000.bin")
    (seq / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    assert get_dataset("kitti", tmp_path, sequence="00").azimuth_times is None
    for text in ('{"params": {"motion_distortion": true}}', '{"params": {"motion_distortion": false}}', "{not json"):
        (seq / "world.json").write_text(text)
        assert get_dataset("kitti", tmp_path, sequence="00").azimuth_times is None
