"""Height above the local ground for every point of a scan or local map, with Patchwork++ as the ground seed.

Patchwork++ (pypatchworkpp) segments the ground of a subsample of the cloud (at most `max_points`,
taken by stride: its cost is linear in the points, and the ground is smooth enough that a
subsample of a local map finds it nearly as well; docs/results.md). It assumes a sensor at the
origin `sensor_height` m above the ground, which holds for a local map in its keyframe's frame as
for a scan. A cloud from a sensor at another height (given, or estimated by
loopclosure/semantics/sensor.py) is shifted up or down for it to that height, so one estimator
(which adapts its thresholds from cloud to cloud) serves every height. Its ground points give a mean
ground height per grid column; empty columns take the nearest column's height; every point is
then measured against its column.
"""
from __future__ import annotations

import contextlib
import os
import sys

import numpy as np

from loopclosure.semantics.grid import Grid


class GroundModel:
    """sensor_height: metres of the sensor above the ground near the origin that Patchwork++ is set
    up for (HDL-64E on KITTI: 1.73); clouds of sensors at other heights say theirs per call."""

    def __init__(self, sensor_height: float = 1.73, max_points: int = 15_000, max_range: float = 120.0):
        self.sensor_height, self.max_points, self.max_range = sensor_height, max_points, max_range
        self._patchwork = None

    def _estimator(self):
        if self._patchwork is None:
            try:
                import pypatchworkpp
            except ImportError as e:  # declared in pyproject; a hint for partial installs
                from slam.errors import DependencyError

                raise DependencyError("the geometric segmenter needs pypatchworkpp: "
                                      "pip install pypatchworkpp==1.4.1") from e
            p = pypatchworkpp.Parameters()
            p.sensor_height, p.max_range, p.min_range = self.sensor_height, self.max_range, 1.0
            p.enable_RNR = False  # reflected-noise removal needs intensity, which local maps lack
            p.verbose = False
            with _quiet_stdout():  # its constructor prints a banner, which would mix into piped output
                self._patchwork = pypatchworkpp.patchworkpp(p)
        return self._patchwork

    def seed(self, points: np.ndarray, sensor_height: float | None = None) -> np.ndarray:
        """(M,) int64 indices into points (N,3) of the ground points of a stride subsample, for a
        sensor sensor_height m above the ground (default: the estimator's)."""
        stride = max(1, -(-len(points) // self.max_points))
        sample = np.zeros((len(points[::stride]), 4), dtype=np.float64)
        sample[:, :3] = points[::stride]
        if sensor_height is not None and sensor_height != self.sensor_height:
            sample[:, 2] += sensor_height - self.sensor_height  # the ground where the estimator expects it
        est = self._estimator()
        est.estimateGround(sample)
        return np.asarray(est.getGroundIndices(), dtype=np.int64) * stride

    def surface(self, cells: np.ndarray, z: np.ndarray, grid: Grid, sensor_height: float | None = None) -> np.ndarray:
        """(size*size,) ground z per column of `grid` from ground points in columns cells (M,) at
        heights z (M,); holes take the nearest column's height; without any ground points, the
        plane sensor_height (default the estimator's) m below the sensor."""
        from scipy import ndimage

        n = grid.size * grid.size
        if len(cells) == 0:
            return np.full(n, -(self.sensor_height if sensor_height is None else sensor_height), dtype=np.float32)
        count = np.bincount(cells, minlength=n)
        mean = (np.bincount(cells, weights=z, minlength=n) / np.maximum(count, 1)).astype(np.float32)
        empty = count == 0
        if empty.any():
            iy, ix = ndimage.distance_transform_edt(empty.reshape(grid.size, grid.size), return_distances=False,
                                                    return_indices=True)
            mean = mean.reshape(grid.size, grid.size)[iy, ix].ravel()
        return mean

    def height(self, points: np.ndarray, ij: np.ndarray, grid: Grid, sensor_height: float | None = None) -> np.ndarray:
        """(N,) float32 metres of points (N,3, sensor frame, z up) above the ground of their column
        ij (N,2) in `grid`, seen by a sensor sensor_height m above the ground (default the estimator's)."""
        if len(points) == 0:
            return np.zeros(0, dtype=np.float32)
        cells = grid.flat(ij)
        seed = self.seed(points, sensor_height)
        return points[:, 2] - self.surface(cells[seed], points[seed, 2], grid, sensor_height)[cells]


@contextlib.contextmanager
def _quiet_stdout():
    """Send what C++ code writes to file descriptor 1 to /dev/null for the duration."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no usable descriptor 1: nothing to protect
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
