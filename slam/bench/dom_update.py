"""Cost of one DOM update per scan at the default settings, against the other local-map builders
and OctoMap itself, in the same process.

    python -m slam.bench.dom_update [--scans 60] [--real ../shared/data/real] [--octomap]

Scans: a simulated drive (64 beams x 2000 columns, about 115k points per scan, moving cars), and
the real KITTI 00 HDL-64E frames in `--real` when present (6 consecutive frames, replayed 10 times
with their ground-truth poses). Every builder gets the same scans and poses; times are wall
milliseconds of `add_scan` (DOM: `update`), median and 90th percentile after a warm-up, and the
ratio to plain accumulation. `--octomap` adds octomap-python's insertPointCloud (free-space rays,
the same 0.3 m leaves, full scans and the DOM's strided subset) when it is installed
(`pip install octomap-python`; not a dependency).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from slam.bench.real_data import REAL_DATA


def simulated_scans(count: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(T_world_sensor, points, labels) of a drive through world 950 at full sensor resolution."""
    from slam.simulation.params import SimParams
    from slam.simulation.drive import drive_pass
    from slam.simulation.places import PlaceWorld

    world = PlaceWorld(950, SimParams(), azimuth_steps=2000)
    scene = world.scene(world.pass_cars(0))
    window = max(count - 10, 2)
    scans = drive_pass(world, scene, 150.0, np.random.default_rng(0), window_m=float(window), warmup_m=10.0)
    return [(s.T_world_sensor, s.points, s.labels) for s in scans[:count]]


def kitti_scans(real: Path, repeats: int = 10) -> list[tuple[np.ndarray, np.ndarray, None]]:
    """The consecutive real frames 0-5 of KITTI 00 with ground truth in the LiDAR frame, repeated."""
    from slam.datasets.kitti import read_bin
    from slam.datasets.poses_io import read_kitti_poses
    from slam.simulation.along import read_tr

    velo, poses = real / "kitti00_frames" / "velodyne", real / "kitti_poses"
    if not (velo / "000000.bin").is_file():
        return []
    Tr = read_tr(poses / "calib_Tr_velo_to_cam.txt", "00")
    T = np.linalg.inv(Tr) @ read_kitti_poses(poses / "00.txt")[:6] @ Tr
    frames = [read_bin(velo / f"{k:06d}.bin")[:, :3].astype(np.float64) for k in range(6)]
    return [(T[k], frames[k], None) for _ in range(repeats) for k in range(6)]


def time_builder(make, scans, warmup: int = 5) -> np.ndarray:
    builder = make()
    out = []
    for T, pts, lab in scans:
        t0 = time.perf_counter()
        builder(T, pts, lab)
        out.append(1e3 * (time.perf_counter() - t0))
    return np.array(out[warmup:])


def builders(octomap: bool) -> dict:
    from slam.config import DomConfig, LocalMapConfig
    from slam.local_maps.dom import DynamicOccupancyMap
    from slam.local_maps.builders import get_local_map

    def dom():
        m = DynamicOccupancyMap(**DomConfig().model_dump())
        return lambda T, p, lab: m.update(T, p, None, 0.6)

    def dom_attributes():
        from loopclosure.semantics.attributes import attributes_from_labels

        m = DynamicOccupancyMap(**DomConfig().model_dump())
        return lambda T, p, lab: m.update(T, p, None if lab is None else attributes_from_labels(lab), 0.6)

    def kind(k):
        def make():
            b = get_local_map(LocalMapConfig(kind=k))
            return lambda T, p, lab: b.add_scan(T, p, lab, 0.6)
        return make

    out = {"accumulate": kind("accumulate"), "scan": kind("scan"), "dom": dom, "dom + label votes": dom_attributes}
    if octomap:
        try:
            import octomap  # noqa: F401
        except ImportError:
            print("octomap-python is not installed: skipping it")
        else:
            out["octomap full scan"] = _octomap(None)
            out["octomap 30k rays"] = _octomap(DomConfig().max_points)
    return out


def _octomap(max_points):
    def make():
        import octomap

        tree = octomap.OcTree(0.3)

        def insert(T, p, lab):
            if max_points and len(p) > max_points:
                p = p[:: int(np.ceil(len(p) / max_points))]
            world = np.ascontiguousarray(p @ T[:3, :3].T + T[:3, 3], dtype=np.float64)
            tree.insertPointCloud(world, np.ascontiguousarray(T[:3, 3], dtype=np.float64), maxrange=60.0)
        return insert
    return make


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=60)
    ap.add_argument("--real", type=Path, default=REAL_DATA)
    ap.add_argument("--octomap", action="store_true")
    args = ap.parse_args()
    sets = {"simulated drive": simulated_scans(args.scans), "KITTI 00 real": kitti_scans(args.real)}
    if not sets["KITTI 00 real"]:
        print(f"no real KITTI frames under {args.real}: simulated scans only")
    for name, scans in sets.items():
        if not scans:
            continue
        npts = int(np.mean([len(s[1]) for s in scans]))
        print(f"\n{name}: {len(scans)} scans, {npts} points each on average")
        base = None
        for label, make in builders(args.octomap).items():
            sample = scans if not label.startswith("octomap full") else scans[: min(len(scans), 12)]
            ms = time_builder(make, sample, warmup=min(5, len(sample) // 3))
            base = np.median(ms) if label == "accumulate" else base
            ratio = f"  {np.median(ms) / base:5.2f}x accumulate" if base else ""
            print(f"  {label:20s} median {np.median(ms):7.1f} ms  p90 {np.percentile(ms, 90):7.1f} ms{ratio}")


if __name__ == "__main__":
    main()
