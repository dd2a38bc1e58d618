"""Dataset readers behind one registry: `get_dataset(name, data_dir, sequence, topic)`."""
from __future__ import annotations

import inspect
import logging
from pathlib import Path

from slam.datasets.base import Dataset, Frame, check_points, iterate
from slam.errors import ConfigError
from slam.registry import Registry

logging.getLogger(__name__).addHandler(logging.NullHandler())

DATASETS: Registry[Dataset] = Registry("dataloader", {
    "kitti": "slam.datasets.kitti:KittiDataset",
    "nclt": "slam.datasets.nclt:NcltDataset",
    "rosbag": "slam.datasets.rosbag:RosbagDataset",
    "folder": "slam.datasets.folder:FolderDataset",
})

__all__ = ["DATASETS", "Dataset", "Frame", "available", "check_points", "get_dataset", "iterate"]


def available() -> list[str]:
    """Names accepted by get_dataset, sorted."""
    return DATASETS.names()


def get_dataset(name: str, data_dir: Path, sequence: str | None = None, topic: str | None = None) -> Dataset:
    """Open a reader by name. Raises ConfigError for an unknown name, or for `sequence`/`topic`
    given to a reader that does not take it; the readers raise DataError for bad data."""
    cls = DATASETS.get(name)
    options = {k: v for k, v in (("sequence", sequence), ("topic", topic)) if v is not None}
    accepted = inspect.signature(cls).parameters
    unused = [k for k in options if k not in accepted]
    if unused:
        raise ConfigError(f"the {name} dataloader takes no {' or '.join(unused)} option")
    return cls(Path(data_dir), **options)
