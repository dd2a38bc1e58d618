"""Labelled triangle meshes: the SemanticKITTI class ids, the Mesh container and a builder of primitives.

World frame: metres, z up. Every triangle carries a class id and an instance id (0 for stuff).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

CAR, ROAD, SIDEWALK, BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN, POLE, SIGN = 10, 40, 48, 50, 51, 70, 71, 72, 80, 81
PARKING = 44  # the car park's parking rows (aliasing.py)
OTHER_STRUCTURE = 52  # containers and roof plant of the industrial world (families.py)


@dataclass
class Mesh:
    """Triangles in the world frame: vertices (V,3) m, triangles (F,3) int, labels/instances (F,) uint32."""

    vertices: np.ndarray
    triangles: np.ndarray
    labels: np.ndarray
    instances: np.ndarray


@lru_cache(maxsize=None)
def _template(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Unit primitive (vertices, triangles): box/cylinder with base at z=0, unit size; sphere of radius 1."""
    import open3d as o3d

    tm = o3d.geometry.TriangleMesh
    m = {"box": lambda: tm.create_box().translate((-0.5, -0.5, 0.0)),
         "cylinder": lambda: tm.create_cylinder(radius=1.0, height=1.0, resolution=8, split=1).translate((0, 0, 0.5)),
         "sphere": lambda: tm.create_sphere(radius=1.0, resolution=5)}[kind]()
    return np.asarray(m.vertices, dtype=float), np.asarray(m.triangles, dtype=np.int64)


class MeshBuilder:
    """Accumulates labelled parts and concatenates them into one Mesh."""

    def __init__(self) -> None:
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._count = 0

    def add_raw(self, v: np.ndarray, f: np.ndarray, labels: np.ndarray | int, instance: int = 0) -> None:
        """Add triangles f (indices into v) with one label each (or one label for all)."""
        lab = np.broadcast_to(np.asarray(labels, dtype=np.uint32), (len(f),))
        self._parts.append((v, f + self._count, lab, np.full(len(f), instance, dtype=np.uint32)))
        self._count += len(v)

    def add(self, kind: str, base: np.ndarray, size: tuple[float, float, float], label: int,
            yaw: float = 0.0, instance: int = 0) -> None:
        """A box/cylinder (base centre at `base`, size = length, width, height) or sphere (centre, radii)."""
        v, f = _template(kind)
        c, s = np.cos(yaw), np.sin(yaw)
        v = v * np.asarray(size)
        v = np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]]) + np.asarray(base)
        self.add_raw(v, f, label, instance)

    def build(self) -> Mesh:
        if not self._parts:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint32), np.zeros(0, np.uint32))
        v, f, lab, ins = (np.concatenate(x) for x in zip(*self._parts))
        return Mesh(v, f, lab, ins)


def car_mesh(slots: np.ndarray, label: int = CAR, instances: np.ndarray | None = None) -> Mesh:
    """Body and cabin boxes of cars at slots (K,6): x, y, z (ground), yaw, length, width;
    instances (K,) ids (default 1..K)."""
    slots = np.asarray(slots, dtype=float).reshape(-1, 6)
    ids = np.arange(1, len(slots) + 1) if instances is None else np.asarray(instances)
    b = MeshBuilder()
    for (x, y, z, yaw, length, width), k in zip(slots, ids):
        c, s = np.cos(yaw), np.sin(yaw)
        b.add("box", (x, y, z + 0.25), (length, width, 0.8), label, yaw, int(k))
        off = -0.1 * length  # cabin sits slightly behind the centre
        b.add("box", (x + c * off, y + s * off, z + 1.05), (0.5 * length, 0.9 * width, 0.5), label, yaw, int(k))
    return b.build()
