"""PSE-Match (Yin et al., T-ITS 2022): semantic spherical projection -> spherical CNN -> NetVLAD.

`describe` segments the local map into attributes (the segmenter named by `segmenter`: geometric by
default, which sees points only; dataset labels only when asked for), drops dynamic and unknown points,
projects each static attribute onto its spherical grid and runs the network.

`describe` output:
- vector = key: the (256,) L2-normalised global descriptor; it does not change when the sensor turns
  about its vertical axis, so Euclidean distance compares places whatever the heading.
- extra: (2, n) float32 azimuth profiles (column means of the structure and object proximity
  grids), from which `distance` estimates the relative yaw by circular cross-correlation, as an
  initial guess for verification. A read-only `YawProfiles` array that carries its FFT, so each
  description is transformed once, not once per comparison.
The weights ship with the package (loopclosure/weights/pse_match.pt), see `pse-slam train`.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from loopclosure.types import Description
from loopclosure.projection import PROXIMITY, spherical_projection
from loopclosure.semantics.attributes import OBJECT, STATIC_ATTRIBUTES, STRUCTURE
from loopclosure.semantics.base import get_segmenter
from loopclosure.types import LocalMap

logger = logging.getLogger(__name__)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "pse_match.pt"
TRAIN_COMMAND = ("pse-slam train --config configs/train/pse_match.yaml, then configs/train/pse_match_refine.yaml "
                 "(the two stages in README.md, PSE-Match section)")


def weights_path(weights: str | Path) -> Path:
    """The weights file for `weights` ("default" is the one shipped in the package)."""
    path = DEFAULT_WEIGHTS if str(weights) == "default" else Path(weights).expanduser()
    if not path.is_file():
        from slam.errors import DependencyError

        raise DependencyError(f"{path}: PSE-Match weights not found; train them with `{TRAIN_COMMAND}`")
    return path


class PSEMatch:
    """The PSE-Match descriptor with trained weights.

    weights: "default" (shipped) or a path written by `pse-slam train`.
    segmenter: "geometric" (points only), "learned" (points only) or "labels" (the map's dataset
        labels: an oracle, for measuring the descriptor apart from the segmentation).
    threads: torch CPU threads for inference (1 keeps it from competing with the SLAM threads).
    min_points: maps with fewer static points get an empty description (never matches).
    sensor_height_m, vertical_fov_deg (lowest, highest), level_tilt_deg: the sensor, for the geometric
        segmenter (None: estimated from the maps; loopclosure/semantics/sensor.py); wall_normal_z: its
        wall-flatness test (None: off); porous_share: its porosity test (None: off); ground_roughness:
        its rough-ground test (None: off).
    """

    name = "pse-match"
    default_max_distance = 0.8  # Euclidean, descriptors are unit vectors (0..2)

    def __init__(self, weights: str = "default", segmenter: str = "geometric", threads: int | None = 1,
                 min_points: int = 100, sensor_height_m: float | None = None,
                 vertical_fov_deg: tuple[float, float] | None = None, level_tilt_deg: float | None = 5.0,
                 wall_normal_z: float | None = None, porous_share: float | None = 0.01,
                 ground_roughness: float | None = 0.06):
        import torch

        from loopclosure.model import load_model

        self.path = weights_path(weights)
        self.model, self.meta = load_model(self.path)
        self.cfg = self.model.cfg
        if threads:
            torch.set_num_threads(threads)
        self.segmenter_name = segmenter
        if vertical_fov_deg is not None and not vertical_fov_deg[0] < vertical_fov_deg[1]:
            from slam.errors import ConfigError

            raise ConfigError(f"vertical_fov_deg is (lowest, highest) elevation: got {tuple(vertical_fov_deg)}")
        self.geometric = {"sensor_height_m": sensor_height_m, "vertical_fov_deg": vertical_fov_deg,
                          "level_tilt_deg": level_tilt_deg, "wall_normal_z": wall_normal_z,
                          "porous_share": porous_share, "ground_roughness": ground_roughness}
        self._segmenters: dict[str, object] = {}
        self._segmenter(segmenter)  # fail early on unknown names or missing weights
        self.min_points = min_points

    def _segmenter(self, name: str):
        if name not in self._segmenters:
            self._segmenters[name] = get_segmenter(name, **(self.geometric if name == "geometric" else {}))
        return self._segmenters[name]

    def attributes(self, local_map: LocalMap) -> np.ndarray:
        """(N,) attributes of the map's points from the configured source."""
        return self._segmenter(self.segmenter_name).segment(local_map.points, local_map.labels,
                                                            view=local_map.segmenter_view())

    def describe_grids(self, grids: np.ndarray) -> np.ndarray:
        """(B, dim) float32 descriptors of (B, 3, 2, n, n) grids."""
        import torch

        with torch.no_grad():
            return self.model(torch.as_tensor(np.asarray(grids, dtype=np.float32)))[0].numpy()

    def describe(self, local_map: LocalMap, azimuth: np.ndarray | None = None) -> Description:
        """azimuth: the map's `point_azimuth`, when the caller has it (pse-match-sc shares it)."""
        attributes = self.attributes(local_map)
        static = np.isin(attributes, STATIC_ATTRIBUTES)
        if int(static.sum()) < self.min_points:
            logger.debug("pse-match: %d static points < %d, empty description", static.sum(), self.min_points)
            zero = np.zeros(self.cfg.dim, dtype=np.float32)
            return Description(zero, zero, yaw_profiles(np.zeros((2, self.cfg.grid), np.float32)))
        grids = spherical_projection(local_map.points, attributes, n=self.cfg.grid, max_range=self.cfg.max_range,
                                     zoom=self.cfg.zoom, azimuth=azimuth)
        vector = self.describe_grids(grids[None])[0].astype(np.float32)
        rows = [STATIC_ATTRIBUTES.index(STRUCTURE), STATIC_ATTRIBUTES.index(OBJECT)]
        profile = grids[rows, PROXIMITY].mean(axis=1).astype(np.float32)  # (2, n) mean over rows
        return Description(vector, vector, yaw_profiles(profile))

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        if not query.vector.any() or not match.vector.any():
            return 2.0, None
        return float(np.linalg.norm(query.vector - match.vector)), relative_yaw(query.extra, match.extra)


class YawProfiles(np.ndarray):
    """(C, n) azimuth profiles carrying the FFT of their zero-mean rows for `relative_yaw` (made
    by `yaw_profiles`). Read-only, so the FFT cannot go stale; views, copies, arithmetic results
    and arrays read back from disk or a pickle carry none and are transformed per call."""

    _yaw_fft: np.ndarray | None = None  # (C, n // 2 + 1) complex
    _yaw_cached = False  # True once _yaw_fft is set (None then means flat rows: no yaw)


def yaw_profiles(profile: np.ndarray) -> YawProfiles:
    """A read-only copy of (C, n) `profile` with its FFT computed once."""
    out = np.array(profile, copy=True).view(YawProfiles)
    out._yaw_fft, out._yaw_cached = _zero_mean_fft(out), True
    out.flags.writeable = False
    return out


def _zero_mean_fft(profile: np.ndarray) -> np.ndarray | None:
    """rfft of the rows less their means, None when every row is constant: from the cache of a
    `YawProfiles` (read-only, so still valid), else computed."""
    if getattr(profile, "_yaw_cached", False) and not profile.flags.writeable:
        return profile._yaw_fft
    p = np.asarray(profile)
    centred = p - p.mean(axis=1, keepdims=True)
    return np.fft.rfft(centred, axis=1) if centred.any() else None


def relative_yaw(query_profile: np.ndarray, match_profile: np.ndarray) -> float | None:
    """Yaw (rad) of the query sensor in the match sensor frame from (C, n) azimuth profiles
    (plain arrays or `YawProfiles`, which skip the forward FFTs; the result is the same).

    A sensor turned by +psi sees at column i what the other sees at column i + k, k = psi n / 2 pi:
    the k maximising the circular cross-correlation sum_i q[i] m[i + k] (FFT) gives psi.
    """
    q = _zero_mean_fft(query_profile)
    if q is None:
        return None
    m = _zero_mean_fft(match_profile)
    if m is None:
        return None
    n = np.shape(query_profile)[1]
    corr = np.fft.irfft(np.conj(q) * m, n=n, axis=1).sum(axis=0)
    k = int(np.argmax(corr))
    return float(np.angle(np.exp(2j * np.pi * k / n)))
