"""A spinning 64-beam LiDAR (HDL-64E-like) ray-cast into labelled meshes with open3d.

Sensor frame: x forward, y left, z up. The head spins clockwise seen from above; the sweep of scan k
spans [stamp - T/2, stamp + T/2] and faces forward at the stamp (as KITTI's camera-triggered scans).
With motion distortion on, every azimuth column is fired from the pose at its own time and its points
are written in the sensor frame of that instant, uncompensated, as a real scan is; the scan's ground
truth is the pose at the stamp.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from slam.simulation.mesh import (BUILDING, CAR, FENCE, PARKING, POLE, ROAD, SIDEWALK, SIGN, TERRAIN, TRUNK,
                                  VEGETATION, Mesh)

if TYPE_CHECKING:
    from slam.simulation.params import SimParams

log = logging.getLogger(__name__)
# Reflectivity per class (0..1) so that intensity carries a little semantic signal, as in real scans.
REFLECTIVITY = {ROAD: 0.22, SIDEWALK: 0.3, TERRAIN: 0.28, BUILDING: 0.35, FENCE: 0.3, VEGETATION: 0.18,
                TRUNK: 0.25, POLE: 0.45, SIGN: 0.9, CAR: 0.5, PARKING: 0.24}


@dataclass
class Scan:
    """One sweep: points (N,3) float32 m in the sensor frame, intensity (N,) float32 in [0,1],
    labels (N,) uint32 SemanticKITTI class, instances (N,) uint32 (0 = none), times (N,) float32
    in [0,1] within the sweep."""

    points: np.ndarray
    intensity: np.ndarray
    labels: np.ndarray
    instances: np.ndarray
    times: np.ndarray


class LabelledScene:
    """A RaycastingScene over meshes, with a vectorised (geometry id, primitive id) -> label lookup."""

    def __init__(self, meshes: list[Mesh]):
        import open3d as o3d

        self._scene = o3d.t.geometry.RaycastingScene()
        offsets, labels, instances, start = {}, [], [], 0
        for m in meshes:
            if len(m.triangles) == 0:
                continue
            gid = self._scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                                            o3d.core.Tensor(m.triangles.astype(np.uint32)))
            offsets[gid], start = start, start + len(m.triangles)
            labels.append(m.labels)
            instances.append(m.instances)
        self._offsets = np.array([offsets[g] for g in range(len(offsets))], dtype=np.int64)
        self._labels, self._instances = np.concatenate(labels), np.concatenate(instances)

    def cast(self, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """rays (N,6) float32 origin + unit direction -> range (N,) m (inf on a miss), geometry ids (N,),
        primitive ids (N,), surface normals (N,3)."""
        import open3d as o3d

        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        return (ans["t_hit"].numpy(), ans["geometry_ids"].numpy(), ans["primitive_ids"].numpy(),
                ans["primitive_normals"].numpy())

    def lookup(self, geometry_ids: np.ndarray, primitive_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels, instances) (K,) uint32 of hit triangles; every id must come from a hit."""
        idx = self._offsets[geometry_ids] + primitive_ids
        return self._labels[idx], self._instances[idx]


def beam_elevations(p: SimParams) -> np.ndarray:
    """(B,) beam elevations in radians, top first: half the beams above fov_split (denser), half below."""
    upper = p.num_beams // 2
    return np.radians(np.concatenate([np.linspace(p.fov_up_deg, p.fov_split_deg, upper, endpoint=False),
                                      np.linspace(p.fov_split_deg, p.fov_down_deg, p.num_beams - upper)]))


class Lidar:
    """Ray pattern (beams x azimuth columns) and noise model from SimParams."""

    def __init__(self, p: SimParams):
        self.p = p
        el = beam_elevations(p)
        self.sweep = (np.arange(p.azimuth_steps) + 0.5) / p.azimuth_steps  # sweep fraction per column
        az = np.pi - 2 * np.pi * self.sweep  # starts behind, faces forward at mid-sweep
        self.cos_el, self.sin_el = np.cos(el).astype(np.float32), np.sin(el).astype(np.float32)
        self.cos_az, self.sin_az = np.cos(az).astype(np.float32), np.sin(az).astype(np.float32)
        ce = self.cos_el[:, None]
        self.dirs = np.stack(  # (B,W,3) float32 unit rays in the sensor frame
            [ce * self.cos_az, ce * self.sin_az, np.repeat(self.sin_el[:, None], len(az), 1)], -1)
        self.times = np.broadcast_to(self.sweep.astype(np.float32), self.dirs.shape[:2]).reshape(-1)
        self.reflect = np.full(256, 0.3, dtype=np.float32)
        for k, v in REFLECTIVITY.items():
            self.reflect[k] = v

    def column_poses(self, pose_at: Callable[[np.ndarray], np.ndarray], stamp: float) -> np.ndarray:
        """(W,4,4) sensor pose in the world for each column (all the pose at `stamp` without distortion)."""
        if not self.p.motion_distortion:
            return np.repeat(pose_at(np.array([stamp])), len(self.sweep), axis=0)
        return pose_at(stamp + (self.sweep - 0.5) / self.p.scan_rate_hz)

    def scan(self, scene: LabelledScene, pose_at: Callable[[np.ndarray], np.ndarray], stamp: float,
             rng: np.random.Generator) -> Scan:
        """Ray-cast one sweep at sequence time `stamp` s; pose_at maps times (K,) s -> (K,4,4) world poses."""
        p, T = self.p, self.column_poses(pose_at, stamp)
        R = T[:, :3, :3].astype(np.float32)
        rays = np.empty(self.dirs.shape[:2] + (6,), dtype=np.float32)  # (B,W,6)
        rays[..., :3] = T[None, :, :3, 3]
        # R @ (cos_el cos_az, cos_el sin_az, sin_el), split so that no (B,W,3,3) product is formed
        horiz = R[:, :, 0] * self.cos_az[:, None] + R[:, :, 1] * self.sin_az[:, None]
        rays[..., 3:] = self.cos_el[:, None, None] * horiz[None] + self.sin_el[:, None, None] * R[None, :, :, 2]
        rays = rays.reshape(-1, 6)
        r, gid, pid, normals = scene.cast(rays)
        keep = (r < p.max_range_m) & (r > p.min_range_m) & (rng.random(len(r), dtype=np.float32) >= p.dropout)
        idx = np.flatnonzero(keep)
        lab, instances = scene.lookup(gid[idx], pid[idx])
        r = r[idx] + np.float32(p.range_noise_m) * rng.standard_normal(len(idx), dtype=np.float32)
        n, d = normals[idx], rays[idx, 3:]
        cos_inc = np.abs(n[:, 0] * d[:, 0] + n[:, 1] * d[:, 1] + n[:, 2] * d[:, 2])
        inten = self.reflect[lab] * (0.4 + 0.6 * cos_inc) + 0.03 * rng.standard_normal(len(idx), dtype=np.float32)
        return Scan(r[:, None] * self.dirs.reshape(-1, 3)[idx], np.clip(inten, 0.0, 0.99), lab, instances,
                    self.times[idx])
