"""Training data for PSE-Match: cached place worlds (synthetic) and KITTI-layout sequences as place sets.

Synthetic worlds: `world_cache` writes every local map of a `PlaceWorld` (points in cm + labels)
once per seed; `place_set` projects them with a segmenter and keeps the grids next to the cache,
so a second run (or another segmenter) never ray-casts again.
Sequences: `sequence_place_set` builds keyframe local maps (every `spacing_m` of travel, +-window/2
of scans around each) from a KITTI-layout sequence with ground-truth poses; revisits are positives.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from loopclosure.training.data import PlaceSet, project_maps
from slam.errors import DataError

log = logging.getLogger(__name__)
Progress = Callable[[str, int, int], None]


@dataclass
class WorldRecipe:
    """How the place worlds of a training run are made (part of the cache file name)."""

    spacing_m: float = 4.0
    passes: int = 3
    azimuth_steps: int = 768
    scan_offsets_m: tuple[float, ...] = (-8.0, -4.0, 0.0, 4.0, 8.0)
    sim_overrides: dict = field(default_factory=dict)

    def tag(self) -> str:
        import hashlib
        import json

        blob = json.dumps([self.spacing_m, self.passes, self.azimuth_steps, list(self.scan_offsets_m),
                           sorted(self.sim_overrides.items()), "views"])  # caches written since keep views
        return hashlib.sha1(blob.encode()).hexdigest()[:8]


TINY_RECIPE = WorldRecipe(spacing_m=6.0, passes=2, azimuth_steps=256, scan_offsets_m=(0.0,),
                          sim_overrides={"blocks_x": 2, "blocks_y": 2, "num_scans": 120, "margin_trees": 20})


def world_cache(cache_dir: Path, seed: int, recipe: WorldRecipe, progress: Progress | None = None) -> Path:
    """The cache file of world `seed` (written now if missing)."""
    from slam.simulation.params import SimParams
    from slam.simulation.places import write_place_cache

    path = Path(cache_dir) / f"world_{seed}_{recipe.tag()}.npz"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_place_cache(path, seed, spacing_m=recipe.spacing_m, passes=recipe.passes,
                          params=SimParams(**recipe.sim_overrides), azimuth_steps=recipe.azimuth_steps,
                          scan_offsets_m=recipe.scan_offsets_m,
                          progress=None if progress is None else (lambda d, n: progress(f"world {seed}", d, n)))
    return path


def place_set(cache: Path, segmenter: str, grid: int, max_range: float, zoom: float,
              progress: Progress | None = None) -> PlaceSet:
    """Grids of a world cache under `segmenter` (computed once, stored beside the cache)."""
    from loopclosure.semantics.base import get_segmenter
    from slam.simulation.places import read_place_cache

    cache = Path(cache)
    seg = get_segmenter(segmenter)
    grids_path = cache.with_name(f"{cache.stem}.{segmenter}-{settings_tag(seg)}.n{grid}.z{zoom:g}.r{max_range:g}.npy")
    try:
        maps, xy, _, pass_id, place_id = read_place_cache(cache)
    except (OSError, KeyError, ValueError) as e:
        raise DataError(cache, f"not a readable place cache ({e}); delete it to rebuild it") from e
    if grids_path.exists():
        grids = np.load(grids_path)
    else:
        grids = project_maps(maps, seg, grid, max_range, zoom,
                             None if progress is None else (lambda d, n: progress(f"project {cache.stem}", d, n)))
        tmp = grids_path.with_name(grids_path.name + ".part.npy")
        np.save(tmp, grids)
        tmp.replace(grids_path)
    return PlaceSet(f"{cache.stem}:{segmenter}", grids, xy, pass_id, place_id)


def settings_tag(segmenter) -> str:
    """8 hex digits of a segmenter's settings (the constructor arguments it keeps as attributes of
    the same name: thresholds, switches), so that grids cached under one setting are not read back
    under another."""
    import hashlib
    import inspect

    names = inspect.signature(type(segmenter).__init__).parameters
    items = sorted((k, repr(getattr(segmenter, k))) for k in names if k != "self" and hasattr(segmenter, k))
    return hashlib.sha1(repr((type(segmenter).__name__, items)).encode()).hexdigest()[:8]


def sequence_place_set(sequence_dir: Path, segmenter: str, grid: int, max_range: float, zoom: float,
                       spacing_m: float = 3.0, window_m: float = 20.0, voxel_size: float = 0.3,
                       map_range: float = 60.0, revisit_m: float = 5.0, min_travel_gap_m: float = 60.0,
                       progress: Progress | None = None) -> PlaceSet:
    """Keyframe local maps of a KITTI-layout sequence with ground truth (poses/NN.txt or poses.txt),
    built as the SLAM run's default builder does (every `spacing_m` of travel, the scans within
    +-window_m/2 of travel, voxelised, cropped). Each map keeps the distance travelled to it; its
    pass is 1 where the drive has been within revisit_m of it more than min_travel_gap_m of travel
    before (a revisit: the queries of `place_recall`), else 0 (the first visit: its references)."""
    from loopclosure.semantics.base import get_segmenter
    from slam import geometry
    from loopclosure.projection import spherical_projection
    from slam.datasets.kitti import KittiDataset
    from slam.local_maps.builders import scan_subset

    seq = KittiDataset(Path(sequence_dir))
    gt = seq.gt_poses
    if gt is None:
        raise DataError(Path(sequence_dir), "no ground-truth poses: training needs them for positives")
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1))])
    keys = np.searchsorted(travelled, np.arange(0.0, travelled[-1], spacing_m))
    seg = get_segmenter(segmenter)
    has_labels = seq.labels_dir.is_dir()
    grids, xy = [], []
    for n_done, k in enumerate(keys):
        near = np.flatnonzero(np.abs(travelled - travelled[k]) <= window_m / 2)[:: 2]
        T_inv = geometry.inv(gt[k])
        pts, lab, view = [], [], None
        for j in near:
            frame = seq[j]
            pts.append(geometry.transform_points(T_inv @ gt[j], frame.points.astype(np.float64)))
            lab.append(frame.labels if frame.labels is not None else np.zeros(len(frame.points), np.uint32))
            view = frame.points if j == k else view
        p, l = np.concatenate(pts), np.concatenate(lab)
        keep = np.einsum("ij,ij->i", p, p) < map_range**2
        p, l, _ = geometry.voxel_downsample(p[keep], voxel_size, l[keep])
        view = seq[k].points if view is None else view  # the keyframe's own sweep, reduced as SLAM's builder does
        view = view[scan_subset(view, map_range, voxel_size)]
        attributes = seg.segment(p, l if has_labels else None, view=view)
        grids.append(spherical_projection(p, attributes, n=grid, max_range=max_range, zoom=zoom).astype(np.float16))
        xy.append(gt[k][:2, 3])
        if progress is not None:
            progress(f"sequence {Path(sequence_dir).name}", n_done + 1, len(keys))
    xy, travel = np.array(xy, np.float32), travelled[keys].astype(np.float32)
    return PlaceSet(str(sequence_dir), np.stack(grids), xy, revisit_passes(xy, travel, revisit_m, min_travel_gap_m),
                    np.arange(len(grids), dtype=np.int32), travel)


def revisit_passes(xy: np.ndarray, travel: np.ndarray, revisit_m: float, min_travel_gap_m: float) -> np.ndarray:
    """(M,) int16 pass of the maps of one drive at xy (M,2) after travel (M,) m: 1 where an earlier
    map at least min_travel_gap_m of travel back lies within revisit_m, else 0."""
    near = np.linalg.norm(xy[:, None] - xy[None], axis=-1) < revisit_m
    earlier = travel[None, :] <= travel[:, None] - min_travel_gap_m  # [i, j]: j is that far before i
    return (near & earlier).any(axis=1).astype(np.int16)
