"""Fast Histogram (Röhling, Mack & Schulz, IROS 2015): the distribution of point ranges of a place.

The histogram has `num_bins` equal bins over [0, max_range] metres of range (the 3D distance of a
point from the keyframe sensor; points beyond max_range are dropped) and is normalised to sum 1.
Range ignores heading, so the histogram is exactly invariant to a yaw turn of the sensor.

Places are compared with the paper's Wasserstein (earth mover's) distance between 1D histograms:
W1 = sum_i |CDF_a[i] - CDF_b[i]| * bin_width, in metres.

`describe` output:
- vector = key: the cumulative histogram times bin_width * sqrt(num_bins), (num_bins,) float32.
  Their Euclidean distance E bounds W1 from both sides, W1 <= E <= sqrt(num_bins) * W1, and equals
  it when the CDFs differ by the same amount in every bin (a shift of a spread-out distribution).
- extra: the (num_bins,) float64 normalised histogram, for `distance`.
An empty map gives all zeros in both.
"""
from __future__ import annotations

import logging

import numpy as np

from loopclosure.types import Description
from loopclosure.types import LocalMap

logger = logging.getLogger(__name__)


class FastHistogram:
    """Range histogram with 1D Wasserstein distance.

    num_bins: histogram bins; 80 over 60 m gives 0.75 m bins. max_range: metres, the histogram's
    upper edge, points farther are dropped; 60 m matches the default local-map crop radius.
    min_points: fewer in-range points give an empty description.
    """

    name = "fast-histogram"

    def __init__(self, num_bins: int = 80, max_range: float = 60.0, min_points: int = 100):
        if num_bins < 1 or not max_range > 0 or min_points < 1:
            from slam.errors import ConfigError

            raise ConfigError(f"fast-histogram: bad params bins={num_bins} range={max_range} "
                              f"min_points={min_points}")
        self.num_bins = num_bins
        self.max_range = float(max_range)
        self.min_points = min_points

    @property
    def bin_width(self) -> float:
        """Metres of range per bin."""
        return self.max_range / self.num_bins

    def histogram(self, points: np.ndarray) -> np.ndarray:
        """(num_bins,) float64 range histogram summing to 1 (zeros if too few points in range)."""
        ranges = np.linalg.norm(np.asarray(points, dtype=np.float64), axis=1)
        ranges = ranges[np.isfinite(ranges) & (ranges <= self.max_range)]
        if len(ranges) < self.min_points:
            logger.debug("fast-histogram: %d points in range < %d, empty description",
                         len(ranges), self.min_points)
            return np.zeros(self.num_bins)
        counts, _ = np.histogram(ranges, bins=self.num_bins, range=(0.0, self.max_range))
        return counts / counts.sum()

    def describe(self, local_map: LocalMap) -> Description:
        """Description of a local map given in the keyframe's sensor frame (see module docstring)."""
        hist = self.histogram(local_map.points)
        vector = (np.cumsum(hist) * (self.bin_width * np.sqrt(self.num_bins))).astype(np.float32)
        return Description(vector=vector, key=vector, extra=hist)

    def distance(self, query: Description, match: Description) -> tuple[float, None]:
        """(1D Wasserstein distance in metres, in [0, max_range]; None: no yaw estimate).

        An empty description is at the maximum distance, max_range, from anything (as in scan-context).
        """
        q, m = np.asarray(query.extra, np.float64), np.asarray(match.extra, np.float64)
        if not q.any() or not m.any():
            return self.max_range, None
        return float(np.abs(np.cumsum(q) - np.cumsum(m)).sum() * self.bin_width), None
