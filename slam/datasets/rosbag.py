"""ROS 1 / ROS 2 bag reader for sensor_msgs/msg/PointCloud2, through rosbags' AnyReader.

DATA is a ROS 1 .bag, a folder of split ROS 1 .bag files, or a ROS 2 bag folder (or a file in
it). Points are in the cloud's header frame (the sensor), metres. Frame.stamp and stamps() are the
header stamps in seconds (the bag record time when a header stamp is zero). No ground truth.
"""
from __future__ import annotations

import logging
import struct
from pathlib import Path
from typing import Any

import numpy as np

from slam.datasets.base import Frame, check_points, checked_index, normalise_times
from slam.errors import BadScanError, DataError, DependencyError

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


class RosbagDataset:
    """PointCloud2 messages of one topic, indexed at construction for random access."""

    def __init__(self, data_dir: str | Path, topic: str | None = None):
        try:
            from rosbags.highlevel import AnyReader
        except ImportError as exc:
            raise DependencyError("reading bags needs rosbags: pip install rosbags") from exc
        self.path = Path(data_dir)
        self.name = self.path.stem
        self.gt_poses: np.ndarray | None = None
        self._reader: Any = None
        try:
            from rosbags.typesys import Stores, get_typestore

            # The default typestore only serves old ROS 2 bags that lack embedded definitions.
            self._reader = AnyReader(_bag_paths(self.path), default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as exc:  # rosbags raises several types for unreadable bags
            raise DataError(self.path, f"cannot open bag ({exc})") from exc
        self.topic = self._choose_topic(topic)
        self._connections = [c for c in self._reader.connections if c.topic == self.topic]
        # (record time ns, header stamp ns, rank among messages recorded at the same time)
        self._index: list[tuple[int, int, int]] = []
        for _, t_ns, raw in self._reader.messages(connections=self._connections):
            rank = self._index[-1][2] + 1 if self._index and self._index[-1][0] == t_ns else 0
            self._index.append((t_ns, _header_stamp_ns(raw, self._reader.is2) or t_ns, rank))
        if not self._index:
            raise DataError(self.path, f"topic {self.topic} has no messages")
        log.info("%s: %d PointCloud2 messages on %s", self.path, len(self._index), self.topic)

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
        msg = self._reader.deserialize(raw, conn.msgtype)
        xyz, times = pointcloud2_arrays(msg, source)
        points, keep = check_points(xyz, source)
        timestamps = None if times is None else normalise_times(times[keep])
        return Frame(index=index, points=points, timestamps=timestamps, stamp=stamp_ns / 1e9)

    def stamps(self) -> np.ndarray | None:
        """(N,) header stamps in seconds (ROS time, usually UTC)."""
        return np.array([s for _, s, _ in self._index], dtype=np.float64) / 1e9

    def to_gt_frame(self, poses: np.ndarray) -> np.ndarray:
        """Identity: bags carry no ground truth of their own."""
        return np.asarray(poses)

    def close(self) -> None:
        """Close the bag files."""
        if getattr(self, "_reader", None) is not None and self._reader.stack is not None:
            self._reader.close()

    def __del__(self) -> None:
        self.close()
