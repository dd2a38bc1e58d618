"""The four semantic attributes of PSE-Match and the SemanticKITTI class -> attribute table."""
from __future__ import annotations

import numpy as np

GROUND, STRUCTURE, OBJECT, DYNAMIC, UNKNOWN = 0, 1, 2, 3, 4
STATIC_ATTRIBUTES = (GROUND, STRUCTURE, OBJECT)
ATTRIBUTE_NAMES = {GROUND: "ground", STRUCTURE: "structure", OBJECT: "object", DYNAMIC: "dynamic",
                   UNKNOWN: "unknown"}

# SemanticKITTI ids (semantic-kitti.yaml); anything not listed is UNKNOWN.
_CLASSES = {
    GROUND: (40, 44, 48, 49, 60, 72),  # road, parking, sidewalk, other-ground, lane-marking, terrain
    STRUCTURE: (50, 52),  # building, other-structure
    OBJECT: (51, 70, 71, 80, 81, 99),  # fence, vegetation, trunk, pole, traffic-sign, other-object
    DYNAMIC: (10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 252, 253, 254, 255, 256, 257, 258, 259),
}
_LUT = np.full(260, UNKNOWN, dtype=np.uint8)
for _attribute, _ids in _CLASSES.items():
    _LUT[list(_ids)] = _attribute


def attributes_from_labels(labels: np.ndarray) -> np.ndarray:
    """(N,) uint8 attributes of SemanticKITTI labels (N,) (the lower 16 bits hold the class)."""
    cls = np.asarray(labels).astype(np.uint32) & 0xFFFF
    out = np.full(cls.shape, UNKNOWN, dtype=np.uint8)
    known = cls < len(_LUT)
    out[known] = _LUT[cls[known]]
    return out


# One SemanticKITTI id per attribute (road, building, other-object, car, unlabeled), for maps that
# carry attributes where labels are expected: attributes_from_labels maps each back to its attribute.
_REPRESENTATIVE = np.array([40, 50, 99, 10, 0], dtype=np.uint32)


def labels_from_attributes(attributes: np.ndarray) -> np.ndarray:
    """(N,) uint32 representative SemanticKITTI ids of attributes (N,) uint8."""
    return _REPRESENTATIVE[np.asarray(attributes, dtype=np.intp)]


def attribute_overlap(truth: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(intersection, union) point counts per attribute GROUND..DYNAMIC (4,) of one cloud's true and
    predicted attributes (N,): summed over clouds, their ratio is the IoU over all points (a point
    predicted UNKNOWN counts as wrong)."""
    inter = np.array([np.count_nonzero((truth == a) & (pred == a)) for a in range(4)], dtype=float)
    union = np.array([np.count_nonzero((truth == a) | (pred == a)) for a in range(4)], dtype=float)
    return inter, union
