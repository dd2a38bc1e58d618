"""Motion compensation of sweeps (deskew): per-point sweep times, from the reader or from azimuth,
and the constant-velocity move of every point to mid-sweep. The one place that decides whether a
sweep is deskewed (`wants_deskew`), for our odometry and for external poses alike, and whether
scans without per-point times get them from azimuth (`resolve_azimuth_times`; with `auto`, from
the scans themselves: `check_sweep_distortion`)."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from slam import geometry

log = logging.getLogger(__name__)

# The sweep-distortion check (`check_sweep_distortion`, for `data.azimuth_timestamps: auto`).
# Deskewing moves each point by (t - 1/2) of the sensor's motion over a sweep, t from its azimuth.
# Two scans of a static world fit one rigid motion best under the right model of their sweeps (raw
# or compensated), but the fit tells the models apart only where the two scans' warps differ: where
# the motion per sweep changes between them (entering or leaving a turn) and where points change
# azimuth (parallax; turning, which carries the points behind the sensor across the seam where the
# sweep starts and ends). Driving straight at a steady speed, the two warps are nearly the same:
# consecutive scans fit as well either way (error per inlier within 3 % on simulated twins,
# distorted or not), and the odometry loses little by leaving such sweeps as they are (straight
# part of the distorted twin: ATE 0.023 m as given, 0.037 m deskewed; loop verification between
# raw sweeps may still suffer: set `always` for data known to be raw). So the check compares the
# two models on pairs of scans across which the sensor turns.
SURVEY_SCANS = 200  # look this far into the sequence at most (scans; 20 s at 10 Hz)
SURVEY_STRIDE = 5  # every 5th scan: pairs 0.5 s apart at 10 Hz, ~15-20 deg apart in a street corner
MIN_TURN_DEG = 10.0  # pairs across which the sensor turns less are not compared
PAIRS = 6  # turning pairs wanted; the survey stops when it has them
MIN_PAIRS = 3  # fewer: no decision from the data, the sweeps are left as given
# Deskew only if the geometric mean of (error per inlier deskewed / as given) over the turning pairs
# is <= 1 - MARGIN, and at most one pair (a passing car, say) is as clearly better as given
# (>= 1 / (1 - MARGIN)). Pairs that say nothing (straight, steady turn, bare surroundings) scatter
# by ~2 % around 1, their mean over 3-6 pairs by ~1 %: 5 % is several times that, and "no clear
# evidence" leaves the scans as given. Geometric means measured on 11 simulated towns (seeds 0-8,
# 11, 12; 32 and 64 beams), each written raw and compensated: raw 0.19-0.86, compensated
# 1.19-3.0; the demo 0.48; real KITTI pairs ~1.02 (tests/test_deskew_decision.py).
MARGIN = 0.05
MAX_SECONDS = 6.0  # a guard only: the survey stops there (it takes ~0.5-2 s on 120k-point scans)


def wants_deskew(points: np.ndarray, timestamps: np.ndarray | None, enabled: bool) -> bool:
    """Whether a sweep gets motion-compensated: `data.deskew` is on and it has one time per point."""
    return timestamps is not None and enabled and len(timestamps) == len(points)


def resolve_azimuth_times(config, dataset) -> bool:
    """Whether frames without per-point times get azimuth times: the SlamConfig's
    `data.azimuth_timestamps`, always / never, or auto: yes when the reader declares its sweeps
    raw (`azimuth_times is True`; no reader here does), else what the scans show
    (`detect_sweep_distortion`; no for scans with per-point times of their own, which are deskewed
    from those, and with `data.deskew` off). The check runs once per dataset object, on the whole
    sequence for a part of it (`Subsequence`: a later session is deskewed as the first), and its
    answer is kept on it."""
    mode = config.data.azimuth_timestamps
    if mode != "auto":
        return mode == "always"
    if getattr(dataset, "azimuth_times", None) is True:
        return True
    if not config.data.deskew:  # times that nothing would use: no check
        return False
    # a part of a sequence (slam.datasets.base.Subsequence: its `base`) gets the sequence's decision
    while hasattr(getattr(dataset, "base", None), "__getitem__"):
        dataset = dataset.base
    key = (config.data.min_range, config.data.max_range, _voxel(config))
    cached = getattr(dataset, "_sweep_distortion", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    found = detect_sweep_distortion(dataset, config)
    try:
        dataset._sweep_distortion = (key, found)
    except AttributeError:  # a dataset that takes no new attributes: checked again next time
        pass
    return found


@dataclass(frozen=True)
class DistortionCheck:
    """What `check_sweep_distortion` found. ratios: per turning pair of scans (`pairs`, indices),
    GICP error per inlier with azimuth deskew over the same as given (< 1: deskewed fits better);
    turns_deg: how far the sensor turned across each; scans_read: scans read by the check."""

    deskew: bool
    reason: str
    ratios: tuple[float, ...] = ()
    turns_deg: tuple[float, ...] = ()
    pairs: tuple[tuple[int, int], ...] = ()
    scans_read: int = 0
    seconds: float = 0.0

    @property
    def mean_ratio(self) -> float | None:
        """The geometric mean of `ratios` (what the decision compares with 1 - MARGIN), or None."""
        return float(np.exp(np.mean(np.log(self.ratios)))) if self.ratios else None

    def summary(self) -> str:
        """One line: the decision and its numbers."""
        head = (f"data.azimuth_timestamps auto: azimuth deskew {'ON' if self.deskew else 'OFF'} "
                f"({self.reason}; {self.scans_read} scans read in {self.seconds:.1f} s)")
        if not self.ratios:
            return head
        lower = sum(r < 1.0 for r in self.ratios)
        pairs = ", ".join(f"{i}-{j}: {t:.0f} deg {r:.3f}"
                          for (i, j), t, r in zip(self.pairs, self.turns_deg, self.ratios))
        return (f"{head}: GICP error per inlier deskewed / as given, geometric mean {self.mean_ratio:.3f} "
                f"(deskew if <= {1 - MARGIN:.2f}), lower on {lower}/{len(self.ratios)} turning pairs [{pairs}]")


def detect_sweep_distortion(dataset, config) -> bool:
    """Whether the scans of `dataset` (no per-point times of their own) are raw sweeps of a
    spinning LiDAR that azimuth deskew improves: `check_sweep_distortion`, logged in one INFO line."""
    check = check_sweep_distortion(dataset, config)
    log.info("%s", check.summary())
    return check.deskew


def _voxel(config) -> float:
    return float(config.odometry.voxel_size or config.data.max_range / 100.0)


def _scaled(T: np.ndarray, a: float) -> np.ndarray:
    """T's motion times `a` (rotation vector and translation): a constant-velocity fraction or
    multiple of a step."""
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(T[:3, :3]).as_rotvec() * a).as_matrix()
    out[:3, 3] = T[:3, 3] * a
    return out


class _Scans:
    """The check's scans: read, cropped to the odometry's range and voxel-downsampled once (the two
    models are compared on the same points), with their GICP clouds; single-threaded throughout
    (deterministic, and faster than two threads on two busy cores)."""

    def __init__(self, dataset, config):
        from slam.errors import BadScanError

        self.dataset, self._bad = dataset, BadScanError
        self.voxel = _voxel(config)
        self.min_range, self.max_range = config.data.min_range, config.data.max_range
        self.read = 0
        self.own_times = False  # a frame came with per-point times

    def load(self, index: int):
        """(points (M,3), GICP cloud) of scan `index`, or None (unreadable, or nearly empty in range)."""
        try:
            frame = self.dataset[index]
        except self._bad:
            return None
        self.read += 1
        if frame.timestamps is not None:
            self.own_times = True
            return None
        xyz = self.downsample(frame.points)
        return (xyz, self.cloud(xyz)) if len(xyz) >= 100 else None

    def downsample(self, points: np.ndarray) -> np.ndarray:
        import small_gicp

        r2 = np.einsum("ij,ij->i", points, points)
        points = np.ascontiguousarray(points[(r2 > self.min_range**2) & (r2 < self.max_range**2)], dtype=np.float64)
        if len(points) == 0:
            return np.zeros((0, 3))
        cloud = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(points), self.voxel, num_threads=1)
        return np.asarray(cloud.points())[:, :3].copy()

    @staticmethod
    def cloud(xyz: np.ndarray):
        import small_gicp

        cloud = small_gicp.PointCloud(np.ascontiguousarray(xyz))
        tree = small_gicp.KdTree(cloud, num_threads=1)
        small_gicp.estimate_covariances(cloud, tree, num_neighbors=20, num_threads=1)
        return cloud, tree

    def align(self, target, source, guess: np.ndarray):
        """GICP of source onto target from `guess`; None unless it converged with 30 % inliers."""
        import small_gicp

        result = small_gicp.align(target[0], source[0], target[1], guess, registration_type="GICP",
                                  max_correspondence_distance=3.0 * self.voxel, num_threads=1, max_iterations=30)
        return result if result.converged and result.num_inliers >= 0.3 * source[0].size() else None


def check_sweep_distortion(dataset, config) -> DistortionCheck:
    """Whether azimuth deskew (`azimuth_timestamps`, `to_mid_sweep`) makes the first scans of
    `dataset` fit each other clearly better than as given; config: the SlamConfig (ranges, voxel).

    Every SURVEY_STRIDE-th scan of the first SURVEY_SCANS is registered to the one before it
    (small_gicp GICP on the odometry's voxel, 3 voxels gate; constant-velocity guess, seeded by
    registering the next scan). The first PAIRS pairs across which the sensor turns at least
    MIN_TURN_DEG (only those tell the two models apart: see the notes above the constants) are
    registered again with both scans deskewed with the estimated motion per sweep (at each scan,
    the mean of the steps on either side). Deskew is kept when, over at least MIN_PAIRS such
    pairs, the geometric mean of (error per inlier deskewed / as given) is at most 1 - MARGIN and
    at most one pair fits as given by that margin better. A sensor that does not turn, scans that
    do not register, or frames with per-point times of their own (deskewed from those): off.
    """
    start = time.perf_counter()
    scans = _Scans(dataset, config)
    n = min(len(dataset), SURVEY_SCANS)
    stamps = dataset.stamps() if callable(getattr(dataset, "stamps", None)) else None
    sweep_s = None
    if stamps is not None and len(stamps) >= n >= 2:
        dt = np.diff(np.asarray(stamps[:n], dtype=np.float64))
        sweep_s = float(np.median(dt[dt > 0])) if (dt > 0).any() else None

    def sweeps_between(i: int, j: int) -> float:
        """Sweeps from scan i to scan j: from the stamps when there are any, else j - i."""
        if sweep_s is not None and stamps[j] > stamps[i]:
            return float(stamps[j] - stamps[i]) / sweep_s
        return float(j - i)

    survey: list[tuple[int, np.ndarray, object]] = []  # (scan index, points, GICP cloud)
    steps: dict[int, tuple] = {}  # k -> (T survey[k] -> survey[k+1], motion per sweep, turn deg, result)
    turning: list[int] = []
    velocity = None  # motion per sweep of the last step that registered
    for index in range(0, n, SURVEY_STRIDE):
        # enough turning pairs, and the step after the last of them (its motion per sweep) tried
        if len(turning) > PAIRS or (len(turning) == PAIRS and turning[-1] < len(survey) - 2):
            break
        if time.perf_counter() - start > MAX_SECONDS:
            log.warning("sweep-distortion check stopped after %.1f s", MAX_SECONDS)
            break
        scan = scans.load(index)
        if scans.own_times:
            return DistortionCheck(False, "the scans carry per-point times: deskewed from those",
                                   scans_read=scans.read, seconds=time.perf_counter() - start)
        if scan is None:
            continue
        xyz, cloud = scan
        if survey and velocity is not None:
            k = len(survey) - 1
            sweeps = sweeps_between(survey[k][0], index)
            result = scans.align(survey[k][2], cloud, _scaled(velocity, sweeps))
            velocity = None
            if result is not None:
                T = geometry.orthonormalize(np.asarray(result.T_target_source))
                velocity = _scaled(T, 1.0 / sweeps)
                turn = float(np.degrees(geometry.rotation_angle(T[:3, :3])))
                steps[k] = (T, velocity, turn, result)
                if turn >= MIN_TURN_DEG:
                    turning.append(k)
        if velocity is None and index + 1 < len(dataset):  # the start, or lost: a velocity from the next scan
            after = scans.load(index + 1)
            result = None if after is None else scans.align(cloud, after[1], np.eye(4))
            if result is not None:
                velocity = _scaled(np.asarray(result.T_target_source), 1.0 / sweeps_between(index, index + 1))
        survey.append((index, xyz, cloud))
    return _compare(scans, survey, steps, turning[:PAIRS], start)


def _motion_at(steps: dict, k: int) -> np.ndarray:
    """Motion per sweep at survey scan k: the mean of the steps into and out of it that registered."""
    around = [steps[m][1] for m in (k - 1, k) if m in steps]
    if len(around) == 1:
        return around[0]
    return geometry.interpolate_poses(around[0], around[1], np.array([0.5]))[0]


def _compare(scans: _Scans, survey: list, steps: dict, turning: list[int], start: float) -> DistortionCheck:
    """The turning pairs registered again deskewed, and the decision."""
    ratios, turns, pairs = [], [], []
    for k in turning:
        T, _, turn, raw = steps[k]
        (i, a, _), (j, b, _) = survey[k], survey[k + 1]
        target = scans.cloud(to_mid_sweep(a, azimuth_timestamps(a), _motion_at(steps, k)))
        source = scans.cloud(to_mid_sweep(b, azimuth_timestamps(b), _motion_at(steps, k + 1)))
        deskewed = scans.align(target, source, T)
        if deskewed is None or not raw.error > 0:
            continue
        ratios.append((deskewed.error / deskewed.num_inliers) / (raw.error / raw.num_inliers))
        turns.append(turn)
        pairs.append((i, j))
    seconds = time.perf_counter() - start
    found = (tuple(ratios), tuple(turns), tuple(pairs), scans.read, seconds)
    if len(ratios) < MIN_PAIRS:
        last = survey[-1][0] + 1 if survey else 0
        why = (f"{len(ratios)} pairs {SURVEY_STRIDE} scans apart in the first {last} scans across which "
               f"the sensor turns >= {MIN_TURN_DEG:g} deg (needs {MIN_PAIRS}): nothing tells raw and "
               f"compensated sweeps apart, scans left as given")
        return DistortionCheck(False, why, *found)
    mean = float(np.exp(np.mean(np.log(ratios))))
    against = sum(r >= 1.0 / (1.0 - MARGIN) for r in ratios)  # pairs clearly better as given
    deskew = mean <= 1.0 - MARGIN and against <= 1
    why = ("deskewed sweeps fit clearly better" if deskew else
           "deskewed sweeps do not fit clearly better" if mean < 1.0 else "the sweeps fit better as given")
    return DistortionCheck(deskew, why, *found)


def sweep_times(frame, azimuth_times: bool) -> np.ndarray | None:
    """A reader's Frame's per-point sweep times, else with `azimuth_times` times derived from azimuth."""
    if frame.timestamps is None and azimuth_times:
        return azimuth_timestamps(frame.points)
    return frame.timestamps


def azimuth_timestamps(points: np.ndarray) -> np.ndarray:
    """(N,) sweep times in [0,1] of a spinning LiDAR from each point's azimuth.

    For a head turning clockwise seen from above whose sweep starts and ends behind the sensor
    (Velodyne HDL-64E in KITTI): t = (pi - atan2(y, x)) / 2pi, so t = 0.5 straight ahead.
    """
    return (np.pi - np.arctan2(points[:, 1], points[:, 0])) / (2.0 * np.pi)


def to_mid_sweep(points: np.ndarray, timestamps: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Motion compensation of a sweep to its middle with KISS-ICP's constant-velocity model:
    (N,3) points with sweep times (N,) in [0,1], moved as if all were taken at mid-sweep.
    delta: (4,4) sensor motion over one sweep (previous pose^-1 @ this pose). Times that do
    not vary (all one value) say nothing about the sweep: the points are returned as given.

    KISS-ICP's `Preprocessor` moves every point by exp((t - 1) log(delta)) (times normalised to
    [0, 1]), one Sophus exponential per point; the same map in closed form over numpy columns
    (`geometry.exp_points`: one vectorised pass, not an exponential per point) and agrees
    with it to 1e-9 m (tests/test_odometry.py::test_deskew_is_kiss_icps)."""
    if len(timestamps) == 0 or not np.ptp(timestamps) > 0:
        return points
    t = np.asarray(timestamps, dtype=np.float64).ravel()
    t = (t - t.min()) / np.ptp(t)
    delta = geometry.orthonormalize(delta)
    omega, v = geometry.se3_log(delta)
    half = geometry.interpolate_poses(np.eye(4), delta, np.array([0.5]))[0]
    # to the sweep's end as KISS-ICP, then half the motion back to mid-sweep
    return geometry.exp_points(np.asarray(points, dtype=np.float64), t - 1.0, omega, v, then=half)
