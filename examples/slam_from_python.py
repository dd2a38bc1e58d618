"""Drive the SLAM loop from your own Python code instead of `pse-slam run`.

    python examples/slam_from_python.py /path/to/kitti/dataset 00 [max_scans]

Reads a KITTI sequence with the project's reader, feeds each scan to `SlamPipeline.process_scan`,
prints every accepted loop as it is found, and at the end the optimised pose of the last scan.
Poses are T_world_sensor (4x4 numpy arrays), the world being the first scan's sensor frame.
"""
import sys

import numpy as np

from slam import SlamPipeline, get_dataset, load_config, resolve_azimuth_times


def main(root: str, sequence: str, max_scans: int | None = None) -> None:
    dataset = get_dataset("kitti", root, sequence=sequence)
    config = load_config(None)
    pipeline = SlamPipeline(config, resolve_azimuth_times(config, dataset))
    n = len(dataset) if max_scans is None else min(max_scans, len(dataset))
    for i in range(n):
        result = pipeline.process_scan(i, dataset[i], stamp=i / config.data.scan_rate_hz)
        for loop in result.loops:
            if loop.result.accepted:
                t = loop.result.T_match_query[:3, 3]
                print(f"loop: scan {loop.query_scan} -> {loop.match_scan}, offset {np.round(t, 2)} m")
    pipeline.finish()
    poses = pipeline.scan_poses()
    print(f"{len(poses)} poses, {len(pipeline.keyframes)} keyframes; last position {np.round(poses[-1][:3, 3], 2)} m")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else None)
