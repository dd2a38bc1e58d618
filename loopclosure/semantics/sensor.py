"""The sensor's mount height, elevation band and tilt: from the config, or estimated from the clouds.

The geometric segmenter needs to know where the ground is (Patchwork++'s seeds) and the highest
elevation the sensor sees (the top of the view over a column). Both used to be the simulator's
HDL-64E values (1.73 m, +2 deg); other sensors (a handheld Livox Avia 0.5-1.5 m above the floor
with a 70 deg circular view, an Ouster OS1 at +-16..22 deg, a HDL-32E at +10/-30 deg) need theirs.

Estimates, each a few ms on a 100k-point cloud (both work on a stride subsample):
- ground plane (`fit_ground_plane`): the lowest point of every 1 m xy column within 15 m that lies
  below the sensor; the plane that most of those column floors lie on (RANSAC over upright planes
  below the sensor, refined by least squares on its inliers) is the ground. Its distance from the
  origin is the mount height, its normal the tilt. A column floor is the ground wherever the
  ground is seen at all, whatever stands on it, so the ground dominates even in a crowded street.
- elevation band (`elevation_band`): the 0.5 and 99.5 percentiles of the elevations of the
  points farther than 2 m (the top from those farther than 10 m), so that the few points above or
  below the beams (the sensor's own offsets, noise) fall outside them.

`SensorModel` keeps one running value per segmenter (the keyframe maps of one run share a sensor):
the median of the latest clouds' heights, the outer quartiles of their elevation bands. Values from
the config are used as they are. An estimate within a tolerance of the reference sensor (the
values the shipped PSE-Match weights were trained with: 0.15 m, 1 degree for the top) is taken as
the reference itself, so that on such data the segmenter is exactly the one the weights know, not
one that jitters with every cloud's estimate (a local map's band is a little wider than a scan's).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE_HEIGHT_M = 1.73  # the simulator's mount (KITTI's HDL-64E)
REFERENCE_FOV_DEG = (-24.8, 2.0)  # the simulator's (HDL-64E's) lowest and highest beams


@dataclass(frozen=True)
class GroundPlane:
    """The ground n . p + height = 0 in the sensor frame: normal (3,) unit with n_z > 0, height:
    metres of the sensor above it; inliers of columns: the support of the fit."""

    normal: np.ndarray
    height: float
    inliers: int
    columns: int

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))


@dataclass(frozen=True)
class SensorState:
    """What the segmenter uses for one cloud: height (m) above the ground, (low, high) elevation
    band (deg), the cloud's ground plane (None when none was fitted) and whether each value came
    from the data (False: from the config or the reference)."""

    height_m: float
    fov_deg: tuple[float, float]
    plane: GroundPlane | None = None
    height_estimated: bool = False
    fov_estimated: bool = False


def _subsample(points: np.ndarray, max_points: int) -> np.ndarray:
    return points[:: max(1, -(-len(points) // max_points))]


def column_floors(points: np.ndarray, cell: float = 1.0, min_range: float = 1.0, max_range: float = 15.0,
                  max_points: int = 12_000) -> np.ndarray:
    """(K,3) float64 lowest point of every `cell` m xy column of the points (N,3) that lie below the
    sensor between min_range and max_range m away horizontally (a stride subsample of at most
    max_points)."""
    p = _subsample(np.asarray(points)[:, :3], max_points).astype(np.float64)
    r = np.hypot(p[:, 0], p[:, 1])
    p = p[(r >= min_range) & (r <= max_range) & (p[:, 2] < 0.0)]
    if len(p) == 0:
        return p
    ij = np.floor(p[:, :2] * (1.0 / cell)) + (max_range / cell + 1)  # >= 0
    key = ij[:, 0] * (2 * max_range / cell + 3) + ij[:, 1]  # exact integers in float64
    order = np.argsort(key * 1024.0 + np.maximum(p[:, 2], -1000.0))  # by column, then lowest first (z in -1000..0)
    k = key[order]
    first = np.ones(len(order), bool)
    first[1:] = k[1:] != k[:-1]
    return p[order[first]]


def fit_ground_plane(points: np.ndarray, threshold: float = 0.08, max_tilt_deg: float = 30.0,
                     min_height: float = 0.2, hypotheses: int = 96, min_inliers: int = 12, min_share: float = 0.3,
                     **floors) -> GroundPlane | None:
    """The dominant low plane of the points (N,3, sensor frame): the upright plane below the sensor
    (tilted at most max_tilt_deg, at least min_height m below the origin) within `threshold` m of
    the most column floors (`column_floors`, keywords in `floors`), or None when fewer than
    min_inliers columns, or than min_share of them, support any. Deterministic (a fixed random sequence)."""
    f = column_floors(points, **floors)
    if len(f) < max(3, min_inliers):
        return None
    rng = np.random.default_rng(0)
    tri = f[rng.integers(0, len(f), (hypotheses, 3))]  # (H,3,3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    n *= np.sign(n[:, 2:3]) + (n[:, 2:3] == 0)
    d = -np.einsum("hk,hk->h", n, tri[ok, 0])  # n . p + d = 0; d is the origin's height above it
    ok = (n[:, 2] >= np.cos(np.radians(max_tilt_deg))) & (d >= min_height)
    if not ok.any():
        return None
    n, d = n[ok], d[ok]
    inlier = np.abs(f @ n.T + d) < threshold  # (K,H)
    count = inlier.sum(axis=0)
    best = int(np.argmax(count))
    need = max(min_inliers, min_share * len(f))
    if count[best] < need:
        return None
    normal, height, sel = n[best], float(d[best]), inlier[:, best]
    for _ in range(2):  # least squares z = a x + b y + c on the inliers, then the inliers again
        q = f[sel]
        a, b, c = np.linalg.lstsq(np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))]), q[:, 2], rcond=None)[0]
        k = np.sqrt(1.0 + a * a + b * b)
        normal, height = np.array([-a, -b, 1.0]) / k, float(-c / k)
        new = np.abs(f @ normal + height) < threshold
        if new.sum() < need or height < min_height:
            return None
        sel = new
    return GroundPlane(normal=normal, height=height, inliers=int(sel.sum()), columns=len(f))


def elevation_band(points: np.ndarray, quantile: float = 0.5, min_range: float = 2.0, top_min_range: float = 10.0,
                   max_points: int = 12_000) -> tuple[float, float] | None:
    """(low, high) degrees: the quantile and 100 - quantile percentiles of the elevations of the
    points (N,3) farther than min_range m, the high one from those farther than top_min_range m
    when there are 100 of them (a near point stands out of its beam by the sensor's own offsets:
    0.1 m at 5 m is a degree); a stride subsample of at most max_points; None when fewer than 100
    points are farther than min_range."""
    p = _subsample(np.asarray(points)[:, :3], max_points).astype(np.float64)
    r2 = p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]
    d2 = r2 + p[:, 2] * p[:, 2]
    near = d2 >= min_range * min_range
    if np.count_nonzero(near) < 100:
        return None
    el = np.degrees(np.arctan2(p[:, 2], np.sqrt(r2)))
    far = d2 >= top_min_range * top_min_range
    low = np.percentile(el[near], quantile)
    high = np.percentile(el[far if np.count_nonzero(far) >= 100 else near], 100.0 - quantile)
    return float(low), float(high)


def levelling_rotation(normal: np.ndarray) -> np.ndarray:
    """(3,3) the rotation about a horizontal axis that turns the unit vector normal (3,) onto +z."""
    n = np.asarray(normal, dtype=np.float64)
    v, c = np.cross(n, [0.0, 0.0, 1.0]), float(n[2])
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


class SensorModel:
    """Mount height and elevation band for a segmenter: given, or estimated and smoothed over clouds.

    height_m / fov_deg: fixed values (None: estimate). window: the running height is the median of
    the latest this many clouds' (1: every cloud its own; a median, so one cloud that sees no ground
    or a table top moves nothing), the band from 4 * window (see fov_estimate). An estimate within
    height_tolerance_m (fov_tolerance_deg for the top of the band) of the reference is the
    reference."""

    def __init__(self, height_m: float | None = None, fov_deg: tuple[float, float] | None = None,
                 window: int = 9, reference_height_m: float = REFERENCE_HEIGHT_M,
                 reference_fov_deg: tuple[float, float] = REFERENCE_FOV_DEG, height_tolerance_m: float = 0.15,
                 fov_tolerance_deg: float = 1.0):
        if height_m is not None and not height_m > 0:
            raise ValueError(f"sensor height must be positive, got {height_m}")
        if fov_deg is not None:
            fov_deg = (float(fov_deg[0]), float(fov_deg[1]))
            if not fov_deg[0] < fov_deg[1]:
                raise ValueError(f"vertical field of view (low, high) must have low < high, got {fov_deg}")
        self.fixed_height, self.fixed_fov = height_m, fov_deg
        self.window = max(1, int(window))
        self.reference_height, self.reference_fov = float(reference_height_m), tuple(map(float, reference_fov_deg))
        self.height_tolerance, self.fov_tolerance = height_tolerance_m, fov_tolerance_deg
        self._heights: list[float] = []  # the latest per-cloud estimates
        self._fovs: list[tuple[float, float]] = []
        self.clouds = 0  # clouds seen

    def _push(self, history: list, value, window: int) -> None:
        if value is not None:
            history.append(value)
            del history[:-window]

    @property
    def height_estimate(self) -> float | None:
        """The running estimate: the median of the latest `window` clouds' (None before any)."""
        return float(np.median(self._heights)) if self._heights else None

    @property
    def fov_estimate(self) -> tuple[float, float] | None:
        """The running band: the lower quartile of the latest 4 * window clouds' lows, the upper
        quartile of their highs (a cloud under open sky or over hidden ground sees less than the
        sensor can, never more; a handheld sensor's height changes, its field of view does not)."""
        if not self._fovs:
            return None
        f = np.asarray(self._fovs)
        return float(np.percentile(f[:, 0], 25)), float(np.percentile(f[:, 1], 75))

    @property
    def height_m(self) -> float:
        """The height in use: the config's, else the running estimate (the reference near it, or
        before any)."""
        if self.fixed_height is not None:
            return float(self.fixed_height)
        h = self.height_estimate
        if h is None or abs(h - self.reference_height) <= self.height_tolerance:
            return float(self.reference_height)
        return float(h)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """The elevation band in use (see height_m); the reference when the estimate's top is near its top."""
        if self.fixed_fov is not None:
            return self.fixed_fov
        f = self.fov_estimate
        if f is None or abs(f[1] - self.reference_fov[1]) <= self.fov_tolerance:
            return (float(self.reference_fov[0]), float(self.reference_fov[1]))
        return (float(f[0]), float(f[1]))

    def update(self, points: np.ndarray, need_plane: bool = False) -> SensorState:
        """Fold the estimates from points (N,3, sensor frame) into the running values; the state to
        segment them with. need_plane: fit the ground plane even when the height is fixed (for the tilt)."""
        self.clouds += 1
        plane = None
        if self.fixed_height is None or need_plane:
            plane = fit_ground_plane(points)
            if self.fixed_height is None and plane is not None:
                self._push(self._heights, plane.height, self.window)
        if self.fixed_fov is None:
            self._push(self._fovs, elevation_band(points), 4 * self.window)  # a fixed property
        return SensorState(self.height_m, self.fov_deg, plane,
                           height_estimated=self.fixed_height is None and self.height_m != self.reference_height,
                           fov_estimated=self.fixed_fov is None and self.fov_deg != self.reference_fov)
