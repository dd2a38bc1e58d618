"""Per-point semantic attributes for description, from three sources behind one interface.

Attributes (uint8): GROUND (road, sidewalk, terrain), STRUCTURE (buildings, walls), OBJECT (poles,
trunks, signs, fences, vegetation), DYNAMIC (cars, people: dropped before description) and UNKNOWN
(unlabelled or outliers: dropped too). Sources:
- "labels": SemanticKITTI class ids carried by the scan (`attributes_from_labels`);
- "geometric": ground, structures, poles and car-sized clusters by geometry, for unlabelled scans;
- "learned": a small range-image network trained on the synthetic labels.
"""
from loopclosure.semantics.attributes import (ATTRIBUTE_NAMES, DYNAMIC, GROUND, OBJECT, STATIC_ATTRIBUTES,
                                              STRUCTURE, UNKNOWN, attributes_from_labels)
from loopclosure.semantics.base import Segmenter, available_segmenters, get_segmenter

__all__ = ["ATTRIBUTE_NAMES", "DYNAMIC", "GROUND", "OBJECT", "STATIC_ATTRIBUTES", "STRUCTURE", "UNKNOWN",
           "Segmenter", "attributes_from_labels", "available_segmenters", "get_segmenter"]
