"""The "labels" segmenter: attributes straight from the dataset's SemanticKITTI labels."""
from __future__ import annotations

import numpy as np

from loopclosure.semantics.attributes import attributes_from_labels


class LabelSegmenter:
    name = "labels"

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None,
                view: np.ndarray | None = None) -> np.ndarray:
        if labels is None:
            from slam.errors import ConfigError

            raise ConfigError("segmenter 'labels' needs per-point labels (a SemanticKITTI labels/ folder); "
                              "use the 'geometric' or 'learned' segmenter for unlabelled data")
        if len(labels) != len(points):
            raise ValueError(f"{len(labels)} labels for {len(points)} points")
        return attributes_from_labels(labels)
