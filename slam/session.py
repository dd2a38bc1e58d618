"""Saved sessions: a finished run's keyframes, descriptions, local maps and graph in one folder.

A later run loads the session and closes loops into it (`SlamPipeline(..., session=...)`); the
session's keyframes stay fixed and the new run is placed in its map frame. `pse-slam relocalize`
finds single scans in it. Folder layout:

    session.json     format, descriptor, counts, anchor (map frame -> ground-truth frame)
    config.yaml      the configuration of the run that made it
    keyframes.npz    ids, scan indices, stamps (s), T_map (K,4,4): optimised keyframe poses of
                     the LiDAR in the map frame
    descriptions.npz vectors, keys and extras of the descriptor, one row per keyframe
    maps.npz         local maps in each keyframe's sensor frame, voxel-downsampled, concatenated
                     (points (P,3) float32, labels (P,) uint32 or none, offsets (K+1,))
    trajectory.npz   per-scan optimised poses in the map frame (N,4,4) and stamps (N,)
    graph.g2o        the pose graph (GTSAM's g2o export)

Arrays only (numpy .npz without pickles), so loading a session runs no code from it.
"""
from __future__ import annotations

import json
import os
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loopclosure.types import Description
from loopclosure.types import LocalMap
from slam import geometry
from slam.errors import ConfigError, DataError
from slam.keyframes import Keyframe

FORMAT = 1


@dataclass
class Session:
    """A saved map. keyframes[i].id == i; keyframes[i].T_odom holds the map pose T_map[i]."""

    folder: Path | None
    descriptor: str
    keyframes: list[Keyframe]
    descriptions: list[Description]
    T_map: np.ndarray  # (K,4,4)
    anchor: np.ndarray  # (4,4) map frame -> the dataset's ground-truth world (as ResultsWriter's anchor)
    scan_poses: np.ndarray  # (N,4,4) per-scan poses in the map frame
    scan_stamps: np.ndarray  # (N,)
    meta: dict

    @property
    def num_keyframes(self) -> int:
        return len(self.keyframes)


def build_session(pipeline, anchor: np.ndarray, stamps: np.ndarray, dataset_name: str) -> Session:
    """The session of a finished pipeline: its keyframes (after the saved map's, when it ran
    against one and was aligned to it) with their optimised map poses."""
    closer = pipeline.loop_closer
    if closer is None:
        raise ConfigError("a session needs loop closure enabled (its descriptions are what later runs search)")
    base = pipeline.session if pipeline.aligned else None
    own = pipeline.keyframe_poses()
    voxel = pipeline.config.session.map_voxel_size
    descriptions = closer.descriptions()
    kfs, poses, descs = [], [], []
    if base is not None:
        kfs, poses, descs = list(base.keyframes), list(base.T_map), list(base.descriptions)
    for k, T in zip(pipeline.keyframes, own):
        lm = k.local_map if k.local_map is not None else LocalMap(np.zeros((0, 3), np.float32))
        pts, lab, _ = geometry.voxel_downsample(np.asarray(lm.points, dtype=np.float64), voxel, lm.labels)
        kfs.append(Keyframe(len(kfs), k.scan, k.stamp, T.copy(), LocalMap(pts.astype(np.float32), lab)))
        poses.append(T)
        descs.append(descriptions[k.id])
    scan_poses = pipeline.scan_poses()
    if base is not None:
        scan_poses = np.concatenate([base.scan_poses, scan_poses])
        stamps = np.concatenate([base.scan_stamps, np.asarray(stamps[: len(pipeline.odom_poses)], dtype=float)])
    meta = {"format": FORMAT, "descriptor": closer.config.descriptor, "num_keyframes": len(kfs),
            "num_scans": len(scan_poses), "sources": ([*base.meta.get("sources", [])] if base else []) + [dataset_name]}
    return Session(None, closer.config.descriptor, kfs, descs, np.stack(poses),
                   base.anchor if base is not None else np.asarray(anchor, dtype=float),
                   scan_poses, np.asarray(stamps[: len(scan_poses)], dtype=float), meta)


def save_session(session: Session, folder: Path, config_yaml: str, graph=None) -> Path:
    """Write `session` into `folder` (replaced as a whole: written beside it, then renamed)."""
    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    kfs = session.keyframes
    np.savez(tmp / "keyframes.npz", ids=np.array([k.id for k in kfs]), scans=np.array([k.scan for k in kfs]),
             stamps=np.array([k.stamp for k in kfs], dtype=float), T_map=session.T_map)
    _save_descriptions(tmp / "descriptions.npz", session.descriptions)
    maps = [k.local_map for k in kfs]
    offsets = np.cumsum([0] + [len(m.points) for m in maps])
    labelled = all(m.labels is not None for m in maps)
    np.savez(tmp / "maps.npz", points=np.concatenate([m.points for m in maps]).astype(np.float32),
             labels=np.concatenate([m.labels for m in maps]).astype(np.uint32) if labelled else np.zeros(0, np.uint32),
             labelled=labelled, offsets=offsets)
    np.savez(tmp / "trajectory.npz", poses=session.scan_poses, stamps=session.scan_stamps)
    (tmp / "config.yaml").write_text(config_yaml)
    if graph is not None:
        graph.write_g2o(tmp / "graph.g2o")
    (tmp / "session.json").write_text(json.dumps({**session.meta, "anchor": session.anchor.tolist()}, indent=1))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    session.folder = folder
    return folder


def _save_descriptions(path: Path, descriptions: list[Description]) -> None:
    extras = [d.extra for d in descriptions]
    if any(e is not None for e in extras) and not all(
            isinstance(e, np.ndarray) and e.shape == extras[0].shape for e in extras):
        raise ConfigError("this descriptor's extra data is not a fixed-shape array; it cannot be saved")
    np.savez(path, vectors=np.stack([d.vector for d in descriptions]), keys=np.stack([d.key for d in descriptions]),
             extras=np.stack(extras) if extras[0] is not None else np.zeros(0))


def load_session(folder: str | Path) -> Session:
    """Read a session folder; DataError names the folder or file and what is wrong."""
    folder = Path(folder)
    meta_path = folder / "session.json"
    if not meta_path.is_file():
        raise DataError(folder, "not a session folder (no session.json); make one with `pse-slam run ... --save-session`")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as e:
        raise DataError(meta_path, f"not valid JSON ({e})") from None
    if meta.get("format") != FORMAT:
        raise DataError(meta_path, f"session format {meta.get('format')!r}, this pse-slam reads {FORMAT}")
    arrays = {}
    for name in ("keyframes", "descriptions", "maps", "trajectory"):
        path = folder / f"{name}.npz"
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays[name] = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise DataError(path, f"missing or unreadable ({e})") from None
    kf, de, mp = arrays["keyframes"], arrays["descriptions"], arrays["maps"]
    for name, need in (("keyframes", ("ids", "scans", "stamps", "T_map")), ("descriptions", ("vectors", "keys", "extras")),
                       ("maps", ("points", "labels", "labelled", "offsets")), ("trajectory", ("poses", "stamps"))):
        missing = [k for k in need if k not in arrays[name]]
        if missing:
            raise DataError(folder / f"{name}.npz", f"lacks {', '.join(missing)}")
    n = len(kf["ids"])
    if not (len(de["vectors"]) == n == len(mp["offsets"]) - 1 == meta.get("num_keyframes")):
        raise DataError(folder, f"inconsistent session: {n} keyframes, {len(de['vectors'])} descriptions, "
                                f"{len(mp['offsets']) - 1} maps, session.json says {meta.get('num_keyframes')}")
    off, labelled = mp["offsets"], bool(mp["labelled"])
    if off[-1] != len(mp["points"]) or (labelled and len(mp["labels"]) != off[-1]):
        raise DataError(folder / "maps.npz", f"offsets end at {off[-1]}, but {len(mp['points'])} points are stored")
    keyframes, descriptions = [], []
    for i in range(n):
        pts = mp["points"][off[i]:off[i + 1]]
        labels = mp["labels"][off[i]:off[i + 1]] if labelled else None
        keyframes.append(Keyframe(i, int(kf["scans"][i]), float(kf["stamps"][i]), kf["T_map"][i], LocalMap(pts, labels)))
        extra = de["extras"][i] if len(de["extras"]) else None
        descriptions.append(Description(de["vectors"][i], de["keys"][i], extra))
    tr = arrays["trajectory"]
    return Session(folder, meta["descriptor"], keyframes, descriptions, kf["T_map"], np.asarray(meta["anchor"]),
                   tr["poses"], tr["stamps"], meta)


def check_compatible(session: Session, descriptor: str) -> None:
    """ConfigError unless the run uses the descriptor the session's descriptions were made with."""
    if session.descriptor != descriptor:
        raise ConfigError(f"{session.folder}: the session was described with {session.descriptor!r}, this run uses "
                          f"{descriptor!r}; pass --descriptor {session.descriptor}")
