"""ROS 1 / ROS 2 bag reader for sensor_msgs/msg/PointCloud2, through rosbags' AnyReader.

DATA is a ROS 1 .bag, a folder of split ROS 1 .bag files, or a ROS 2 bag folder (or a file in
it). Points are in the cloud's header frame (the sensor), metres. Frame.stamp and stamps() are the
header stamps in seconds (the bag record time when a header stamp is zero). No ground truth.
`read_bag_odometry` reads an odometry topic (Odometry, pose or tf messages) of the same bag,
`read_static_tf` its /tf_static transforms and the clouds' frame, `tf_chain` joins frames through them.
"""
from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from slam import geometry
from slam.datasets.base import Frame, SensorFrameTruth, check_points, checked_index, normalise_times
from slam.errors import BadScanError, DataError, DependencyError, SlamError

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TIME_FIELDS = ("t", "time", "timestamp")  # Ouster/Livox `t`, Velodyne `time`, Hesai `timestamp`
# sensor_msgs/PointField datatype codes -> numpy kinds (byte order added per message).
_DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_arrays(msg: Any, source: str) -> tuple[np.ndarray, np.ndarray | None]:
    """((N,3) float64 x,y,z, (N,) float64 raw per-point times or None) of a PointCloud2 message.

    Honours point_step, row_step padding, field offsets, datatypes and is_bigendian; vectorised.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise BadScanError(source, f"PointCloud2 has no field(s) {missing}; fields: {sorted(fields)}")
    time_name = next((n for n in TIME_FIELDS if n in fields), None)
    wanted = ["x", "y", "z"] + ([time_name] if time_name else [])
    order = ">" if msg.is_bigendian else "<"
    try:
        dtype = np.dtype({
            "names": wanted,
            "formats": [order + _DATATYPES[fields[n].datatype] for n in wanted],
            "offsets": [fields[n].offset for n in wanted],
            "itemsize": msg.point_step,
        })
    except (KeyError, ValueError) as exc:
        raise BadScanError(source, f"unsupported PointCloud2 layout ({exc})") from exc
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row_bytes = msg.width * msg.point_step
    if msg.height * msg.row_step > data.size or row_bytes > msg.row_step:
        raise BadScanError(source, f"PointCloud2 data is {data.size} bytes, layout needs "
                           f"{msg.height} rows x {msg.row_step} bytes ({msg.width} x {msg.point_step})")
    # Drop row padding, then view the contiguous bytes as structured points.
    rows = data[: msg.height * msg.row_step].reshape(msg.height, msg.row_step)[:, :row_bytes]
    cloud = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float64)
    times = cloud[time_name].astype(np.float64) if time_name else None
    return xyz, times


def _header_stamp_ns(rawdata: bytes, is_ros2: bool) -> int:
    """Header stamp (ns) read from the serialized bytes without deserialising the cloud.

    ROS 1: uint32 seq, then uint32 sec, nsec. ROS 2 CDR: 4-byte encapsulation, then int32 sec,
    uint32 nanosec, byte order given by byte 1 (1 = little endian). Both start at byte 4.
    """
    if len(rawdata) < 12:
        return 0
    order = "<" if not is_ros2 or rawdata[1] == 1 else ">"
    sec, nsec = struct.unpack_from(order + ("iI" if is_ros2 else "II"), rawdata, 4)
    return sec * 1_000_000_000 + nsec


def _bag_paths(path: Path) -> list[Path]:
    if not path.exists():
        raise DataError(path, "bag not found")
    if path.is_file():
        return [path] if path.suffix == ".bag" else [path.parent]  # a ROS 2 .db3/.mcap: its folder
    split = sorted(path.glob("*.bag"))
    return split or [path]


def open_bag(path: Path) -> Any:
    """An opened rosbags AnyReader over a ROS 1 .bag, a folder of split .bag files or a ROS 2 bag."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise DependencyError("reading bags needs rosbags: pip install rosbags") from exc
    paths = _bag_paths(path)
    try:
        # The default typestore only serves old ROS 2 bags that lack embedded definitions.
        reader = AnyReader(paths, default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises several types for unreadable bags
        raise DataError(path, f"cannot open bag ({exc})") from exc
    return reader


class RosbagDataset(SensorFrameTruth):
    """PointCloud2 messages of one topic, indexed at construction for random access."""

    def __init__(self, data_dir: str | Path, topic: str | None = None):
        self.path = Path(data_dir)
        self.name = self.path.stem
        self.gt_poses: np.ndarray | None = None
        self._reader: Any = open_bag(self.path)
        self.topic = self._choose_topic(topic)
        self._connections = [c for c in self._reader.connections if c.topic == self.topic]
        # (record time ns, header stamp ns, rank among messages recorded at the same time)
        self._index: list[tuple[int, int, int]] = []
        for _, t_ns, raw in self._reader.messages(connections=self._connections):
            rank = self._index[-1][2] + 1 if self._index and self._index[-1][0] == t_ns else 0
            self._index.append((t_ns, _header_stamp_ns(raw, self._reader.is2) or t_ns, rank))
        if not self._index:
            raise DataError(self.path, f"topic {self.topic} has no messages")
        self.stamps_source = f"{self.path} [{self.topic}]"
        self.ends_early_s = self._check_coverage()
        log.info("%s: %d PointCloud2 messages on %s", self.path, len(self._index), self.topic)

    def _check_coverage(self) -> float:
        """Seconds between this topic's last message and the end of the bag (logged when the
        topic stops well before the bag does, e.g. a driver that died half-way)."""
        last_ns = self._index[-1][0]
        end_ns = int(getattr(self._reader, "end_time", last_ns) or last_ns)
        gap = max(0.0, (end_ns - last_ns) / 1e9)
        stamps = np.array([t for t, _, _ in self._index], dtype=np.float64) / 1e9
        period = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
        if period > 0 and gap > 10 * period:
            log.warning("%s: topic %s stops %.1f s before the bag ends (%d messages); only those are used",
                        self.path, self.topic, gap, len(self._index))
        return gap

    def _choose_topic(self, topic: str | None) -> str:
        clouds = sorted(t for t, info in self._reader.topics.items() if info.msgtype == POINTCLOUD2)
        listing = ", ".join(clouds) or "none"
        if topic is not None:
            if topic not in clouds:
                raise DataError(self.path, f"no PointCloud2 topic {topic!r}; PointCloud2 topics: {listing}")
            return topic
        if len(clouds) != 1:
            raise DataError(self.path, f"choose a topic; PointCloud2 topics: {listing}")
        return clouds[0]

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, index: int) -> Frame:
        index = checked_index(index, len(self))
        t_ns, stamp_ns, rank = self._index[index]
        # Messages sharing a record time come back in bag order; pick ours by its rank among them.
        found = list(self._reader.messages(connections=self._connections, start=t_ns, stop=t_ns + 1))
        conn, _, raw = found[rank]
        source = f"{self.path} [{self.topic} #{index}]"
        try:
            msg = self._reader.deserialize(raw, conn.msgtype)
        except Exception as exc:  # rosbags raises several types for a corrupt message
            raise BadScanError(source, f"cannot decode the message ({exc})") from exc
        xyz, times = pointcloud2_arrays(msg, source)
        points, keep = check_points(xyz, source)
        timestamps = None if times is None else normalise_times(times[keep])
        return Frame(index=index, points=points, timestamps=timestamps, stamp=stamp_ns / 1e9)

    def stamps(self) -> np.ndarray | None:
        """(N,) header stamps in seconds (ROS time, usually UTC)."""
        return np.array([s for _, s, _ in self._index], dtype=np.float64) / 1e9

    def close(self) -> None:
        """Close the bag files."""
        if getattr(self, "_reader", None) is not None and self._reader.stack is not None:
            self._reader.close()

    def __del__(self) -> None:
        self.close()


# --- Odometry topics of the same bag ---------------------------------------------------------

ODOMETRY, TFMESSAGE = "nav_msgs/msg/Odometry", "tf2_msgs/msg/TFMessage"
POSE_STAMPED, POSE_COV = "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped"
ODOMETRY_TYPES = (ODOMETRY, POSE_COV, POSE_STAMPED, TFMESSAGE)
_ROS_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])  # ROS x y z rx ry rz -> GTSAM rx ry rz x y z


def ros_covariance(values: Any) -> np.ndarray | None:
    """(6,6) covariance in GTSAM order (rotation rad first, then translation m) of a ROS pose
    covariance (36 floats, row-major, order x y z rx ry rz); None when ROS marks it unknown
    (all zeros, or -1 first) or it is not finite. Only reordered: it stays in the message's
    header frame (the parent, e.g. odom), as ROS gives it (position error in that frame, rotation
    error about its fixed axes); slam.odometry.external.body_covariance moves it to the body."""
    C = np.asarray(values, dtype=np.float64).reshape(6, 6)
    if not np.isfinite(C).all() or not C.any() or C[0, 0] < 0:
        return None
    return C[np.ix_(_ROS_TO_GTSAM, _ROS_TO_GTSAM)]


def _stamp_ns(header: Any, record_ns: int) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec) or record_ns


def _pose(position: Any, orientation: Any) -> np.ndarray | None:
    v = np.array([position.x, position.y, position.z, orientation.x, orientation.y, orientation.z, orientation.w])
    norm = np.linalg.norm(v[3:])
    if not np.isfinite(v).all() or norm < 1e-6:
        return None
    return geometry.from_xyz_quat(np.r_[v[:3], v[3:] / norm])


def _samples(msg: Any, msgtype: str, record_ns: int) -> Iterator[tuple]:
    """(child frame or None, parent frame, stamp ns, pose (4,4) or None, covariance or None) per pose."""
    if msgtype == TFMESSAGE:
        for tf in msg.transforms:
            pose = _pose(tf.transform.translation, tf.transform.rotation)
            yield tf.child_frame_id, tf.header.frame_id, _stamp_ns(tf.header, record_ns), pose, None
    elif msgtype == POSE_STAMPED:
        pose = _pose(msg.pose.position, msg.pose.orientation)
        yield None, msg.header.frame_id, _stamp_ns(msg.header, record_ns), pose, None
    else:
        child = msg.child_frame_id if msgtype == ODOMETRY else None
        p = msg.pose.pose
        yield (child, msg.header.frame_id, _stamp_ns(msg.header, record_ns), _pose(p.position, p.orientation),
               ros_covariance(msg.pose.covariance))


def _odometry_type(reader: Any, path: Path, topic: str) -> str:
    types = {t: info.msgtype for t, info in reader.topics.items()}
    listing = ", ".join(f"{t} ({types[t]})" for t in sorted(types) if types[t] in ODOMETRY_TYPES) or "none"
    if topic not in types:
        raise DataError(path, f"no topic {topic!r}; odometry topics: {listing}")
    if types[topic] not in ODOMETRY_TYPES:
        raise DataError(path, f"topic {topic} is {types[topic]}, not one of {', '.join(ODOMETRY_TYPES)}; "
                        f"odometry topics: {listing}")
    return types[topic]


class BagOdometry(NamedTuple):
    """An odometry topic's samples: stamps (M,) s, poses (M,4,4) T_parent_child, covariances (M,6,6)
    or None (GTSAM order, in the parent frame: see ros_covariance), the child (body) frame (None when
    the messages name none, as PoseStamped) and the parent frame, without a leading '/'."""

    stamps: np.ndarray
    poses: np.ndarray
    covariances: np.ndarray | None
    child_frame: str | None
    parent_frame: str | None


def read_bag_odometry(bag_path: str | Path, topic: str, child_frame: str | None = None) -> BagOdometry:
    """The samples of an odometry topic of a bag.

    topic: nav_msgs/msg/Odometry or geometry_msgs/msg/PoseWithCovarianceStamped / PoseStamped (the
    body frame in header.frame_id), or tf2_msgs/msg/TFMessage (/tf), where child_frame is required
    and the transforms parent -> child_frame are taken. For Odometry, child_frame (optional) keeps
    the messages with that child_frame_id. Stamps are header stamps (record time when zero) and
    must increase; an exact repeat of the previous sample is dropped with a warning. Covariances:
    pose.covariance in GTSAM order, not rotated into another frame; None unless every pose has one.
    Raises DataError (naming the bag and topic) for poses of several parent or child frames and
    for messages that cannot be decoded.
    """
    path = Path(bag_path)
    reader = open_bag(path)
    try:
        msgtype = _odometry_type(reader, path, topic)
        if child_frame is not None and msgtype not in (ODOMETRY, TFMESSAGE):
            log.warning("%s: %s messages carry no child frame; ignoring child_frame %r", path, msgtype, child_frame)
        by_child = msgtype == TFMESSAGE or (msgtype == ODOMETRY and child_frame is not None)
        rows, children, parents, kept = [], set(), set(), set()
        for record_ns, msg in _decoded(reader, path, topic):
            for child, parent, stamp_ns, pose, cov in _samples(msg, msgtype, record_ns):
                children.add(child)
                if not by_child or _frame(child) == _frame(child_frame):
                    rows.append((stamp_ns, pose, cov))
                    parents.add(_frame(parent))
                    kept.add(_frame(child))
    finally:
        reader.close()
    seen = ", ".join(sorted(c for c in children if c)) or "none"
    if by_child and not rows:
        need = "a tf topic needs child_frame (the sensor or body frame)" if child_frame is None else \
            f"no pose with child frame {child_frame!r}"
        raise DataError(path, f"topic {topic}: {need}; child frames seen: {seen}")
    if not rows:
        raise DataError(path, f"topic {topic} has no messages")
    if len(parents) > 1:
        raise DataError(path, f"topic {topic}: poses in several parent frames ({', '.join(sorted(parents))})")
    kept.discard("")
    if len(kept) > 1:
        raise DataError(path, f"topic {topic}: poses of several child frames ({', '.join(sorted(kept))}); "
                        "choose one (--tf-child)")
    stamps, poses, covs = _odometry_arrays(path, topic, rows, msgtype in (ODOMETRY, POSE_COV))
    return BagOdometry(stamps, poses, covs, next(iter(kept), None), parents.pop() or None)


def _decoded(reader: Any, path: Path, topic: str) -> Iterator[tuple[int, Any]]:
    """(record time ns, decoded message) of one topic; DataError naming bag and topic when a
    message cannot be decoded."""
    number = 0
    try:
        for conn, record_ns, raw in reader.messages(connections=[c for c in reader.connections if c.topic == topic]):
            number += 1
            yield record_ns, reader.deserialize(raw, conn.msgtype)
    except SlamError:
        raise
    except Exception as exc:  # rosbags raises several types for a corrupt message or chunk
        raise DataError(path, f"topic {topic}: cannot decode message {number} ({exc})") from exc


def _frame(name: str | None) -> str:
    """A tf frame id compared without a leading '/' (ROS 1 often writes '/base_link')."""
    return (name or "").strip().lstrip("/")


TF_STATIC = "/tf_static"


def read_static_tf(bag_path: str | Path, cloud_topic: str | None = None) -> tuple[str | None, list[tuple]]:
    """(the LiDAR frame, the static transforms) of a bag.

    The LiDAR frame is the header frame_id of the first PointCloud2 on cloud_topic (default: the
    bag's only PointCloud2 topic; None when it has several or the clouds name no frame). The static
    transforms are every /tf_static (parent, child, T_parent_child), the last one of each pair kept.
    Raises DataError for a cloud_topic that is not a PointCloud2 topic, a transform that is not
    rigid (zero or non-finite quaternion or translation) or a message that cannot be decoded.
    """
    path = Path(bag_path)
    reader = open_bag(path)
    try:
        clouds = sorted(t for t, info in reader.topics.items() if info.msgtype == POINTCLOUD2)
        if cloud_topic is not None and cloud_topic not in clouds:
            raise DataError(path, f"no PointCloud2 topic {cloud_topic!r}; PointCloud2 topics: {', '.join(clouds) or 'none'}")
        cloud_topic = cloud_topic or (clouds[0] if len(clouds) == 1 else None)
        lidar = None
        if cloud_topic is not None:
            lidar = next((_frame(m.header.frame_id) for _, m in _decoded(reader, path, cloud_topic)), None) or None
        edges: dict[tuple[str, str], np.ndarray] = {}
        if reader.topics.get(TF_STATIC) is not None and reader.topics[TF_STATIC].msgtype == TFMESSAGE:
            for _, msg in _decoded(reader, path, TF_STATIC):
                for tf in msg.transforms:
                    pair = (_frame(tf.header.frame_id), _frame(tf.child_frame_id))
                    T = _pose(tf.transform.translation, tf.transform.rotation)
                    if T is None:
                        raise DataError(path, f"{TF_STATIC}: transform {pair[0]} -> {pair[1]} has a zero or "
                                        "non-finite quaternion or translation")
                    edges[pair] = T
    finally:
        reader.close()
    return lidar, [(p, c, T) for (p, c), T in edges.items()]


def tf_chain(edges: list[tuple], source: str, target: str) -> tuple[np.ndarray, list[str]] | None:
    """(T_source_target, the frames on the way) through transforms edges (parent, child,
    T_parent_child), each usable either way; the identity when source is target; None when no
    chain joins them. T_source_target is the target frame's pose in the source frame (e.g.
    T_base_lidar), so that T_world_target = T_world_source @ T_source_target."""
    source, target = _frame(source), _frame(target)
    links: dict[str, list[tuple[str, np.ndarray]]] = {}
    for parent, child, T in edges:
        links.setdefault(_frame(parent), []).append((_frame(child), T))
        links.setdefault(_frame(child), []).append((_frame(parent), geometry.inv(T)))
    found = {source: (np.eye(4), [source])}
    queue = [source]
    while queue:  # breadth first: the shortest chain
        frame = queue.pop(0)
        if frame == target:
            return found[frame]
        T, way = found[frame]
        for nxt, step in links.get(frame, []):
            if nxt not in found:
                found[nxt] = (T @ step, way + [nxt])
                queue.append(nxt)
    return None


def _odometry_arrays(path: Path, topic: str, rows: list[tuple],
                     has_cov: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    bad = next((i for i, r in enumerate(rows) if r[1] is None), None)
    if bad is not None:
        raise DataError(path, f"topic {topic}: pose {bad + 1} has a zero or non-finite quaternion or position")
    stamps = np.array([r[0] for r in rows], dtype=np.int64)
    poses = np.stack([r[1] for r in rows])
    same = (np.diff(stamps) == 0) & np.all(np.abs(poses[1:] - poses[:-1]) < 1e-12, axis=(1, 2))
    number = np.flatnonzero(np.r_[True, ~same])  # 0-based sample numbers kept, for messages
    if same.any():
        log.warning("%s: topic %s: dropped %d exact repeats of the previous pose", path, topic, same.sum())
    stamps, poses = stamps[number], poses[number]
    back = np.flatnonzero(np.diff(stamps) <= 0)
    if back.size:
        i = back[0] + 1
        raise DataError(path, f"topic {topic}: pose {number[i] + 1} at {stamps[i] / 1e9:.9f} s is not after "
                        f"pose {number[i - 1] + 1} at {stamps[i - 1] / 1e9:.9f} s; odometry must move forward in time")
    covs = [rows[k][2] for k in number]
    known = sum(c is not None for c in covs)
    if 0 < known < len(covs):
        log.warning("%s: topic %s: %d of %d poses lack a covariance; ignoring covariances", path, topic,
                    len(covs) - known, len(covs))
    elif has_cov and not known:
        log.warning("%s: topic %s: no pose covariance is known (all zeros, -1 or not finite); keyframe edges "
                    "get the pose_graph noise model", path, topic)
    return stamps / 1e9, poses, np.stack(covs) if known == len(covs) else None
