"""PSE-Match (Yin et al., T-ITS 2022): semantic spherical projection -> spherical CNN -> NetVLAD.

`describe` segments the local map into attributes (dataset labels when the map carries them, else
the geometric segmenter; or the one named by `segmenter`), drops dynamic and unknown points,
projects each static attribute onto its spherical grid and runs the network.

`describe` output:
- vector = key: the (256,) L2-normalised global descriptor; it does not change when the sensor turns
  about its vertical axis, so Euclidean distance compares places whatever the heading.
- extra: (2, n) float32 azimuth profiles (column means of the structure and object proximity
  grids), from which `distance` estimates the relative yaw by circular cross-correlation, as an
  initial guess for verification.
The weights ship with the package (loopclosure/weights/pse_match.pt), see `pse-slam train`.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from loopclosure.descriptors.base import Description, register
from loopclosure.projection import PROXIMITY, spherical_projection
from loopclosure.semantics import OBJECT, STATIC_ATTRIBUTES, STRUCTURE, get_segmenter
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


@register("pse-match")
class PSEMatch:
    """The PSE-Match descriptor with trained weights.

    weights: "default" (shipped) or a path written by `pse-slam train`.
    segmenter: "auto" (labels when the map has them, else geometric), "labels", "geometric", "learned".
    threads: torch CPU threads for inference (1 keeps it from competing with the SLAM threads).
    min_points: maps with fewer static points get an empty description (never matches).
    """

    name = "pse-match"
    default_max_distance = 0.8  # Euclidean, descriptors are unit vectors (0..2)

    def __init__(self, weights: str = "default", segmenter: str = "auto", threads: int | None = 1,
                 min_points: int = 100):
        import torch

        from loopclosure.model import load_model

        self.path = weights_path(weights)
        self.model, self.meta = load_model(self.path)
        self.cfg = self.model.cfg
        if threads:
            torch.set_num_threads(threads)
        self.segmenter_name = segmenter
        self._segmenters: dict[str, object] = {}
        if segmenter != "auto":
            self._segmenter(segmenter)  # fail early on unknown names or missing weights
        self.min_points = min_points

    def _segmenter(self, name: str):
        if name not in self._segmenters:
            self._segmenters[name] = get_segmenter(name)
        return self._segmenters[name]

    def attributes(self, local_map: LocalMap) -> np.ndarray:
        """(N,) attributes of the map's points from the configured source."""
        name = self.segmenter_name
        if name == "auto":
            name = "labels" if local_map.labels is not None else "geometric"
        return self._segmenter(name).segment(local_map.points, local_map.labels)

    def describe_grids(self, grids: np.ndarray) -> np.ndarray:
        """(B, dim) float32 descriptors of (B, 3, 2, n, n) grids."""
        import torch

        with torch.no_grad():
            return self.model(torch.as_tensor(np.asarray(grids, dtype=np.float32)))[0].numpy()

    def describe(self, local_map: LocalMap) -> Description:
        attributes = self.attributes(local_map)
        static = np.isin(attributes, STATIC_ATTRIBUTES)
        if int(static.sum()) < self.min_points:
            logger.debug("pse-match: %d static points < %d, empty description", static.sum(), self.min_points)
            zero = np.zeros(self.cfg.dim, dtype=np.float32)
            return Description(zero, zero, np.zeros((2, self.cfg.grid), np.float32))
        grids = spherical_projection(local_map.points, attributes, n=self.cfg.grid, max_range=self.cfg.max_range,
                                     zoom=self.cfg.zoom)
        vector = self.describe_grids(grids[None])[0].astype(np.float32)
        rows = [STATIC_ATTRIBUTES.index(STRUCTURE), STATIC_ATTRIBUTES.index(OBJECT)]
        profile = grids[rows, PROXIMITY].mean(axis=1).astype(np.float32)  # (2, n) mean over rows
        return Description(vector, vector, profile)

    def distance(self, query: Description, match: Description) -> tuple[float, float | None]:
        if not query.vector.any() or not match.vector.any():
            return 2.0, None
        return float(np.linalg.norm(query.vector - match.vector)), relative_yaw(query.extra, match.extra)


def relative_yaw(query_profile: np.ndarray, match_profile: np.ndarray) -> float | None:
    """Yaw (rad) of the query sensor in the match sensor frame from (C, n) azimuth profiles.

    A sensor turned by +psi sees at column i what the other sees at column i + k, k = psi n / 2 pi:
    the k maximising the circular cross-correlation sum_i q[i] m[i + k] (FFT) gives psi.
    """
    q = query_profile - query_profile.mean(axis=1, keepdims=True)
    m = match_profile - match_profile.mean(axis=1, keepdims=True)
    if not q.any() or not m.any():
        return None
    n = q.shape[1]
    corr = np.fft.irfft(np.conj(np.fft.rfft(q, axis=1)) * np.fft.rfft(m, axis=1), n=n, axis=1).sum(axis=0)
    k = int(np.argmax(corr))
    return float(np.angle(np.exp(2j * np.pi * k / n)))
