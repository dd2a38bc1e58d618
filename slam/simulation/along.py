"""A procedural world laid out along a given trajectory (e.g. a KITTI ground truth), and its scans.

World frame: the trajectory's (metres, z up); for KITTI, the first LiDAR pose's frame. The car keeps to
the right-hand lane: the road centreline runs lane_offset_m to the left of the sensor path, as in the
town. One distance map to the nearest centreline sample (every pass at once) decides what goes where:
road within road_width/2, curb and sidewalk, then lots (buildings or yards) and open land with trees.
Everything is placed once in world coordinates, so a revisited street looks the same on every pass and
nothing stands in the corridor of any pass. The town's pieces are reused (town.Lot, add_tree, street
lights, signs, parked cars; mesh, sensor and writer).

Ground: where passes overlap, their ground heights (sensor z - mount_height_m) are averaged, because
real ground truth disagrees in z at revisits (KITTI 08 by up to 6 m). Scans are therefore cast from
`AlongWorld.render_poses`: the given poses with z put mount_height_m above this ground.
"""
from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter, gaussian_filter1d, map_coordinates
from scipy.spatial import cKDTree

from slam import geometry
from slam.errors import DataError
from slam.simulation.ground import Terrain
from slam.simulation.mesh import ROAD, SIDEWALK, TERRAIN, Mesh, MeshBuilder
from slam.simulation.town import (LIGHT_ARM_M, LIGHT_M, PARKED_CAR_M, SIGN_M, TREE_SIDEWALK_FRACTION, Lot, add_sign,
                                   add_street_light, add_tree, furnish_sidewalk)
from slam.simulation.world import World

if TYPE_CHECKING:
    from slam.simulation.params import SimParams

log = logging.getLogger(__name__)
CELL = 0.5  # m, distance map, height grid and fine ground mesh
COARSE = 4  # cells per coarse ground quad, away from the streets
SAMPLE_M = 0.25  # centreline sample spacing, m (under a cell, so the rasterised line has no gaps)
EXTEND_M = 40.0  # road continued straight past both ends of the trajectory, m
MAX_END_SLOPE = 0.08  # of the extensions
NEAR_SMOOTH_M, FAR_SMOOTH_M, BLEND_M = 1.0, 12.0, 25.0  # ground smoothing near / far from the road, blend width
MAX_PUSH_M, MIN_LOT_DEPTH_M, LOT_RETRY_M = 4.0, 6.0, 2.0  # lot set back on curves; shallowest lot; next try
FAR_TREE_AREA_M2 = 600.0  # open land per scattered tree, as in the default town's margin
LOT, LIGHT, SIGN_BIT, TREE, CAR_BIT = 1, 2, 4, 8, 16  # bits of the placement raster


@dataclass
class Centreline:
    """Road centreline samples every SAMPLE_M m in trajectory order: xy (M,2) m, ground z (M,) m (passes
    averaged), unit tangents (M,2), arc length s (M,) m."""

    xy: np.ndarray
    z: np.ndarray
    tangent: np.ndarray
    s: np.ndarray

    def index(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1))


def road_centreline(poses_velo: np.ndarray, p: SimParams) -> Centreline:
    """The centreline of the road under (N,4,4) LiDAR poses in the world, extended EXTEND_M past both ends."""
    left = poses_velo[:, :2, 1] / np.linalg.norm(poses_velo[:, :2, 1], axis=1, keepdims=True)
    c = poses_velo[:, :2, 3] + p.lane_offset_m * left
    z = poses_velo[:, 2, 3] - p.mount_height_m
    keep = np.r_[True, np.linalg.norm(np.diff(c, axis=0), axis=1) > 1e-3]  # standing still adds nothing
    c, z = c[keep], z[keep]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))]
    if s[-1] < 1.0:
        raise DataError(None, f"the trajectory must move at least 1 m to lay a road along it ({s[-1]:.2f} m)")
    ends = []
    for s_end, s_in in ((0.0, min(5.0, s[-1])), (s[-1], max(s[-1] - 5.0, 0.0))):  # heading out of the ends
        a, b = _at(s, c, z, s_in), _at(s, c, z, s_end)
        u = (b[:2] - a[:2]) / np.linalg.norm(b[:2] - a[:2])
        slope = np.clip((b[2] - a[2]) / np.linalg.norm(b[:2] - a[:2]), -MAX_END_SLOPE, MAX_END_SLOPE)
        ends.append(np.r_[b[:2] + EXTEND_M * u, b[2] + slope * EXTEND_M])
    pts = np.vstack([ends[0], np.column_stack([c, z]), ends[1]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))]
    grid = np.arange(0.0, s[-1], SAMPLE_M)
    xy = np.column_stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])])
    tangent = np.gradient(xy, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    z = _pass_average(xy, np.interp(grid, s, pts[:, 2]), tangent, p.road_width_m / 2)
    return Centreline(xy, z, tangent, grid)


def _at(s: np.ndarray, c: np.ndarray, z: np.ndarray, where: float) -> np.ndarray:
    return np.array([np.interp(where, s, c[:, 0]), np.interp(where, s, c[:, 1]), np.interp(where, s, z)])


def _pass_average(xy: np.ndarray, z: np.ndarray, tangent: np.ndarray, radius: float) -> np.ndarray:
    """(M,) ground z of samples (M,2) along the polyline, averaged with every sample within `radius` m,
    so that passes over one street get one height. Each neighbour's z is carried to the sample on a plane:
    the gradient along the two roads' directions where they cross, along the neighbour's road otherwise."""
    slope = gaussian_filter1d(np.gradient(z, SAMPLE_M), 2.0 / SAMPLE_M, mode="nearest")  # dz/ds along the line
    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
    i, j = np.concatenate([pairs[:, 0], pairs[:, 1]]), np.concatenate([pairs[:, 1], pairs[:, 0]])
    ti, tj, d = tangent[i], tangent[j], xy[i] - xy[j]
    det = ti[:, 0] * tj[:, 1] - ti[:, 1] * tj[:, 0]
    crossing = np.abs(det) > 0.5
    safe = np.where(crossing, det, 1.0)
    gx = (tj[:, 1] * slope[i] - ti[:, 1] * slope[j]) / safe
    gy = (ti[:, 0] * slope[j] - tj[:, 0] * slope[i]) / safe
    rise = np.where(crossing, gx * d[:, 0] + gy * d[:, 1], slope[j] * np.einsum("ij,ij->i", tj, d))
    total = z + np.bincount(i, weights=z[j] + rise, minlength=len(z))
    return total / (1.0 + np.bincount(i, minlength=len(z)))


@dataclass
class GroundField:
    """Rasters of CELL m, cell (i, j) centred at origin + CELL * (i, j) (world xy, m): distance (m) to the
    nearest centreline sample, that sample's index, and ground height z (m, without the curb)."""

    origin: np.ndarray
    distance: np.ndarray
    nearest: np.ndarray
    z: np.ndarray
    samples: np.ndarray  # (M,2) the centreline samples, world xy (m)

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the cells holding world (x, y), clipped to the grid."""
        i = np.clip(np.rint((np.asarray(x) - self.origin[0]) / CELL).astype(int), 0, self.z.shape[0] - 1)
        return i, np.clip(np.rint((np.asarray(y) - self.origin[1]) / CELL).astype(int), 0, self.z.shape[1] - 1)

    def height(self, x, y):
        """Ground z (m) at world (x, y), bilinear; a float for scalar input."""
        ij = np.stack([(np.asarray(x, float) - self.origin[0]) / CELL, (np.asarray(y, float) - self.origin[1]) / CELL])
        z = map_coordinates(self.z, ij.reshape(2, -1), order=1, mode="nearest").reshape(ij.shape[1:])
        return float(z) if z.ndim == 0 else z

    def dist(self, x: float, y: float) -> float:
        """Distance (m) from world (x, y) to the nearest centreline sample of its cell."""
        return float(np.hypot(*(np.array([x, y]) - self.samples[self.nearest[self.cell(x, y)]])))

    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        """World x (W,1) and y (1,H) of the cell centres."""
        W, H = self.z.shape
        return (self.origin[0] + CELL * np.arange(W))[:, None], (self.origin[1] + CELL * np.arange(H))[None, :]


def ground_field(cl: Centreline, p: SimParams, rng: np.random.Generator) -> GroundField:
    """Distance map and ground height over the centreline's bounding box plus margin_m: the road's
    height across the street, blending into smoothed, gently rolling land away from it."""
    origin = cl.xy.min(axis=0) - p.margin_m
    shape = np.ceil((cl.xy.max(axis=0) + p.margin_m - origin) / (CELL * COARSE)).astype(int) * COARSE + 1
    owner = np.full(shape, -1, dtype=np.int64)
    ij = np.rint((cl.xy - origin) / CELL).astype(int)
    owner[ij[:, 0], ij[:, 1]] = np.arange(len(cl.xy))
    ind = distance_transform_edt(owner < 0, return_distances=False, return_indices=True)
    nearest = owner[ind[0], ind[1]]
    g = GroundField(origin, np.empty(0), nearest, np.empty(shape), cl.xy)
    X, Y = g.coords()
    g.distance = np.hypot(X - cl.xy[nearest, 0], Y - cl.xy[nearest, 1])
    zn = cl.z[nearest]
    near, far = gaussian_filter(zn, NEAR_SMOOTH_M / CELL), gaussian_filter(zn, FAR_SMOOTH_M / CELL, truncate=3.0)
    w = np.clip((g.distance - _street_band(p)) / BLEND_M, 0.0, 1.0)
    terrain = Terrain.random(rng, p.terrain_amplitude_m, p.terrain_wavelength_m)
    g.z = near + w * (far - near + terrain.height(np.broadcast_to(X, shape), np.broadcast_to(Y, shape)))
    return g


def _street_band(p: SimParams) -> float:
    """Distance from the centreline (m) within which the ground is meshed finely: road, curb, sidewalk."""
    return p.road_width_m / 2 + p.sidewalk_width_m + 1.0


def add_ground_along(b: MeshBuilder, g: GroundField, p: SimParams) -> None:
    """Height-field ground on the raster: CELL quads in the street band, COARSE x CELL quads beyond;
    road, a curb step (over one cell) up to the sidewalk, terrain beyond."""
    rh = p.road_width_m / 2
    W, H = g.z.shape
    X, Y = g.coords()
    Z = g.z + p.curb_height_m * (g.distance >= rh + 0.05)
    v = np.column_stack([np.broadcast_to(X, Z.shape).ravel(), np.broadcast_to(Y, Z.shape).ravel(), Z.ravel()])
    nb = ((W - 1) // COARSE, (H - 1) // COARSE)
    fine = g.distance[:-1, :-1].reshape(nb[0], COARSE, nb[1], COARSE).min(axis=(1, 3)) < _street_band(p)
    ci, cj = np.nonzero(np.repeat(np.repeat(fine, COARSE, 0), COARSE, 1))
    bi, bj = np.nonzero(~fine)
    faces, labels = [], []
    for a, step in ((ci * H + cj, 1), ((bi * H + bj) * COARSE, COARSE)):
        corners = (a, a + H * step, a + H * step + step, a + step)
        faces += [np.column_stack(corners[:3]), np.column_stack([a, corners[2], corners[3]])]
        d = sum(g.distance.ravel()[k] for k in corners) / 4  # at the quad centre
        lab = np.where(d < rh, ROAD, np.where(d < rh + p.sidewalk_width_m, SIDEWALK, TERRAIN))
        labels += [lab, lab]
    b.add_raw(v, np.concatenate(faces), np.concatenate(labels))


class _PathLot(Lot):
    """A lot beside a curved street: `origin` is the middle of its front line (world xy, m), `u` runs
    along the street and `n` away from it (unit vectors); boxes are turned to the street."""

    def __init__(self, b: MeshBuilder, ground: GroundField, p: SimParams, rng: np.random.Generator,
                 width: float, depth: float, origin: np.ndarray, u: np.ndarray, n: np.ndarray):
        super().__init__(b, ground, p, rng, (-width / 2, width / 2), depth)
        self.origin, self.u, self.n, self.yaw = origin, u, n, float(np.arctan2(u[1], u[0]))

    def xy(self, a: float, d: float) -> tuple[float, float]:
        x, y = self.origin + a * self.u + d * self.n
        return float(x), float(y)

    def put(self, a: float, d: float, z: float, sa: float, sd: float, h: float, label: int) -> None:
        self.b.add("box", (*self.xy(a, d), z), (sa, sd, h), label, self.yaw)


@dataclass
class _Spot:
    """A point at a set distance from the road: xy (2,) and ground z (m), unit vectors n (away from the
    road) and u (along it, in the pass's direction), heading = yaw of u (rad), c the centreline point."""

    xy: np.ndarray
    z: float
    n: np.ndarray
    u: np.ndarray
    c: np.ndarray

    @property
    def base(self) -> tuple[float, float, float]:
        return float(self.xy[0]), float(self.xy[1]), self.z

    @property
    def heading(self) -> float:
        return float(np.arctan2(self.u[1], self.u[0]))


def _left(u: np.ndarray) -> np.ndarray:
    return np.array([-u[1], u[0]])


class _Placer:
    """Puts lots, street furniture, parked-car slots and scattered trees on the ground field, each once in
    world coordinates; `taken` (a raster of bits LOT, LIGHT, ...) keeps later passes from repeating them."""

    def __init__(self, b: MeshBuilder, cl: Centreline, g: GroundField, p: SimParams, rng: np.random.Generator):
        self.b, self.cl, self.g, self.p, self.rng = b, cl, g, p, rng
        self.taken = np.zeros(g.z.shape, np.uint8)
        self.rh = p.road_width_m / 2
        self.front = self.rh + p.sidewalk_width_m  # where lots begin
        self.slots: list[tuple[float, ...]] = []

    def rect(self, origin: np.ndarray, u: np.ndarray, n: np.ndarray, a0: float, a1: float, d0: float,
             d1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Cells (ii, jj) centred in the rectangle origin + a u + d n (a0 <= a <= a1, d0 <= d <= d1, m) and
        their d; None where it leaves the grid."""
        corners = np.array([origin + a * u + d * n for a in (a0, a1) for d in (d0, d1)])
        lo = np.floor((corners.min(axis=0) - self.g.origin) / CELL).astype(int)
        hi = np.ceil((corners.max(axis=0) - self.g.origin) / CELL).astype(int)
        if np.any(lo < 0) or np.any(hi >= self.g.z.shape):
            return None
        I, J = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        rx, ry = self.g.origin[0] + CELL * I - origin[0], self.g.origin[1] + CELL * J - origin[1]
        a, d = rx * u[0] + ry * u[1], rx * n[0] + ry * n[1]
        m = (a >= a0) & (a <= a1) & (d >= d0) & (d <= d1)
        return I[m], J[m], d[m]

    def free(self, xy: np.ndarray, bits: int, radius: float) -> bool:
        """Nothing of `bits` within a square of half-side radius (m) around xy."""
        r, (i, j) = int(np.ceil(radius / CELL)), self.g.cell(*xy)
        return not np.any(self.taken[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1] & bits)

    def mark(self, xy: np.ndarray, bit: int) -> None:
        self.taken[self.g.cell(*xy)] |= bit

    def spot(self, s: float, side: float, lat: float) -> _Spot | None:
        """The point `lat` m from the road beside arc length s on `side` (+1 left, -1 right), moved onto
        the edge of every pass's corridor at once; None where that is ambiguous (junctions)."""
        k = self.cl.index(s)
        q0 = self.cl.xy[k] + lat * side * _left(self.cl.tangent[k])
        c = self.cl.xy[self.g.nearest[self.g.cell(*q0)]]
        dist = np.linalg.norm(q0 - c)
        if dist < 1e-6:
            return None
        n = (q0 - c) / dist
        q = c + lat * n
        if abs(self.g.dist(*q) - lat) > 0.25:
            return None
        u = _left(n) if _left(n) @ self.cl.tangent[k] >= 0 else -_left(n)
        return _Spot(q, self.g.height(*q), n, u, c)

    def place(self, s: float, side: float, lat: float, bit: int, radius: float, make) -> None:
        """make(spot) at the spot(s, side, lat), unless something of `bit` is within radius (m) of it."""
        sp = self.spot(s, side, lat)
        if sp is not None and self.free(sp.xy, bit, radius):
            make(sp)
            self.mark(sp.xy, bit)

    def lots(self) -> None:
        """Lots along both sides of the whole centreline; where a lot does not fit, try again a little on."""
        p, rng = self.p, self.rng
        for side in (1.0, -1.0):
            s = rng.uniform(0.0, p.lot_min_m)
            while s < self.cl.s[-1]:
                w = rng.uniform(p.lot_min_m, p.lot_max_m)
                depth = (rng.uniform(p.block_min_m, p.block_max_m) + p.road_width_m) / 2 - self.front  # as the town's
                s += w if self.lot(s + w / 2, side, w, depth) else LOT_RETRY_M

    def lot(self, s: float, side: float, width: float, depth: float) -> bool:
        """Fill a lot `width` m wide and up to `depth` m deep facing arc length s, set back up to MAX_PUSH_M
        where the road curves, cut short by other roads and lots; False if it does not fit."""
        u = self.cl.tangent[self.cl.index(s)]
        n = side * _left(u)
        origin = self.cl.xy[self.cl.index(s)] + self.front * n
        cells = self.rect(origin, u, n, -width / 2, width / 2, 0.0, MAX_PUSH_M + depth)
        if cells is None:
            return False
        ii, jj, d = cells
        bad = (self.g.distance[ii, jj] < self.front - 0.25) | ((self.taken[ii, jj] & LOT) > 0)
        rows = np.zeros(int((MAX_PUSH_M + depth) / CELL) + 2, bool)
        rows[(d[bad] / CELL).astype(int)] = True
        ok = np.flatnonzero(~rows[:int(MAX_PUSH_M / CELL) + 1])
        if len(ok) == 0:
            return False
        blocked = np.flatnonzero(rows[ok[0]:])
        depth = min(depth, ((blocked[0] if len(blocked) else len(rows) - ok[0]) - 1) * CELL)
        if depth < MIN_LOT_DEPTH_M:
            return False
        origin = origin + ok[0] * CELL * n
        _PathLot(self.b, self.g, self.p, self.rng, width, depth, origin, u, n).fill()
        ii, jj, _ = self.rect(origin, u, n, -width / 2, width / 2, 0.0, depth)
        self.taken[ii, jj] |= LOT
        return True

    def furniture(self) -> None:
        """Street lights, signs, street trees and parked cars in stretches as long as the town's streets
        between junctions, with the junctions' gap (front on either side) left bare, as in the town."""
        s0, p = 0.0, self.p
        while s0 < self.cl.s[-1]:
            s1 = min(s0 + self.rng.uniform(p.block_min_m, p.block_max_m) + p.road_width_m, self.cl.s[-1])
            for side in (1.0, -1.0) if s1 - s0 > 2 * self.front + 4.0 else ():
                self.sidewalk(s0 + self.front, s1 - self.front, side)
            s0 = s1

    def sidewalk(self, s0: float, s1: float, side: float) -> None:
        """One side of the stretch [s0, s1] of arc length (m), furnished as a sidewalk of the town
        (town.furnish_sidewalk), each piece only where it stays clear of the others of its kind."""
        p, rng, b, rh = self.p, self.rng, self.b, self.rh

        def light(a: float) -> None:
            self.place(s0 + a, side, rh + LIGHT_M, LIGHT, 0.6 * p.pole_spacing_m, lambda sp: add_street_light(
                b, rng, sp.base, tuple(sp.c + (rh + LIGHT_ARM_M) * sp.n), float(np.arctan2(sp.n[1], sp.n[0]))))

        def sign(a: float) -> None:
            self.place(s0 + a, side, rh + SIGN_M, SIGN_BIT, 8.0, lambda sp: add_sign(b, rng, sp.base, sp.heading))

        def tree(a: float) -> None:
            self.place(s0 + a, side, rh + TREE_SIDEWALK_FRACTION * p.sidewalk_width_m, TREE, 5.0,
                       lambda sp: add_tree(b, self.g, rng, *sp.xy))

        def car(a: float, car_len: float, car_w: float, yaw: float) -> None:
            sp = self.spot(s0 + a + car_len / 2, side, rh + PARKED_CAR_M)
            if sp is not None:
                self.park(sp, car_len, car_w, yaw + sp.heading)

        furnish_sidewalk(rng, p, s1 - s0, 0.0, light, sign, tree, car)

    def park(self, sp: _Spot, length: float, width: float, yaw: float) -> None:
        """A car slot at the spot if its footprint keeps to the edge of this street's road (clear of every
        pass's lane, out of junctions: the road nearest to it runs along it) and clear of parked cars."""
        cells = self.rect(sp.xy, sp.u, sp.n, -length / 2, length / 2, -width / 2, width / 2)
        if cells is None:
            return
        ii, jj, _ = cells
        corners = [sp.xy + a * sp.u + d * sp.n for a in (-length / 2, length / 2) for d in (-width / 2, width / 2)]
        d = np.r_[self.g.distance[ii, jj], [self.g.dist(*q) for q in corners]]
        along = np.abs(self.cl.tangent[self.g.nearest[ii, jj]] @ sp.u)
        if (np.any(self.taken[ii, jj] & CAR_BIT) or d.min() < self.rh - 2.4 or d.max() > self.rh + 0.3
                or along.min() < 0.9):
            return
        self.slots.append((*sp.base, yaw, length, width))
        self.taken[ii, jj] |= CAR_BIT

    def far_trees(self) -> None:
        """Trees scattered over the open land off the streets and lots, at the town margin's density."""
        W, H = self.g.z.shape
        for _ in range(int(W * H * CELL**2 / FAR_TREE_AREA_M2)):
            x, y = self.g.origin + self.rng.uniform((0.0, 0.0), (W - 1.0, H - 1.0)) * CELL
            if self.g.dist(x, y) > self.front + 1.0 and self.free((x, y), LOT | TREE, 3.0):
                add_tree(self.b, self.g, self.rng, x, y)
                self.mark((x, y), TREE)


@dataclass
class AlongWorld:
    """A world along a trajectory: its road centreline, ground rasters, the static mesh and parked-car
    slots (S,6): x, y, z (ground), yaw, length, width (m, rad); `cars(present)` as World's."""

    centreline: Centreline
    ground: GroundField
    static: Mesh
    car_slots: np.ndarray
    mount_height: float

    cars = World.cars

    def render_poses(self, poses_velo: np.ndarray) -> np.ndarray:
        """(N,4,4) LiDAR poses to cast scans from: the given rotation (orthonormalised) and xy, z
        mount_height above the ground (which lies between passes that disagree in z)."""
        T = geometry.orthonormalize(np.asarray(poses_velo, dtype=float))
        T[:, 2, 3] = self.ground.height(T[:, 0, 3], T[:, 1, 3]) + self.mount_height
        return T


def build_world_along(poses_velo: np.ndarray, params: SimParams, seed: int) -> AlongWorld:
    """The world along (N,4,4) LiDAR poses in the world frame (z up, metres); the same poses, params and
    seed give the same world, and other seeds other buildings, furniture and cars."""
    rng = np.random.default_rng([seed, 20])
    cl = road_centreline(np.asarray(poses_velo, dtype=float), params)
    g = ground_field(cl, params, rng)
    b = MeshBuilder()
    add_ground_along(b, g, params)
    placer = _Placer(b, cl, g, params, rng)
    placer.lots()
    placer.furniture()
    placer.far_trees()
    world = AlongWorld(cl, g, b.build(), np.array(placer.slots, dtype=float).reshape(-1, 6), params.mount_height_m)
    log.info("world along %.0f m of road: %d static triangles, %d car slots, grid %dx%d",
             cl.s[-1], len(world.static.triangles), len(world.car_slots), *g.z.shape)
    return world


def pose_track(stamps: np.ndarray, poses: np.ndarray):
    """pose_at(times (K,) s) -> (K,4,4) for Lidar.scan: poses (N,4,4) at stamps (N,) s (increasing),
    interpolated (slerp, linear translation) between them and extrapolated from the end pairs."""
    stamps, poses = np.asarray(stamps, dtype=float), np.asarray(poses, dtype=float)
    if len(poses) == 1:
        return lambda times: np.repeat(poses, len(times), axis=0)

    def pose_at(times: np.ndarray) -> np.ndarray:
        t = np.asarray(times, dtype=float)
        k = np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(stamps) - 2)
        alpha = (t - stamps[k]) / (stamps[k + 1] - stamps[k])
        return geometry.blend(poses[k], poses[k + 1], alpha)

    return pose_at


def simulate_along(output_dir: Path, poses_cam: np.ndarray, tr: np.ndarray, seed: int = 0, *,
                   params: SimParams | None = None, stamps: np.ndarray | None = None,
                   num_scans: int | None = None, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write (or reuse) scans along given poses in the KITTI layout and return OUT/sequences/00.

    poses_cam: (N,4,4) left-camera poses as in a KITTI poses file (written to OUT/poses/00.txt as
    given); tr: (4,4) Velodyne -> left camera (calib.txt); stamps: (N,) s (default index / scan rate).
    The world is laid along all N poses; scans are cast at the first num_scans (default all) from
    `AlongWorld.render_poses`, also written, in the camera frame, to OUT/poses/00_render.txt. Parked cars
    stay for the whole drive. Resumable as `simulate`: the manifest holds a hash of poses, Tr and stamps.
    """
    from slam.datasets.poses_io import write_kitti
    from slam.simulation.params import SimParams
    from slam.simulation.sensor import LabelledScene, Lidar
    from slam.simulation.writer import KittiWriter, velo_to_cam_poses

    p = params or SimParams()
    poses_cam, tr = np.asarray(poses_cam, dtype=float), np.asarray(tr, dtype=float)
    if poses_cam.ndim != 3 or poses_cam.shape[1:] != (4, 4) or tr.shape != (4, 4):
        raise DataError(None, f"need poses (N,4,4) and Tr (4,4), got {poses_cam.shape} and {tr.shape}")
    stamps = np.arange(len(poses_cam)) / p.scan_rate_hz if stamps is None else np.asarray(stamps, dtype=float)
    if stamps.shape != (len(poses_cam),) or np.any(np.diff(stamps) <= 0):
        raise DataError(None, f"need {len(poses_cam)} increasing stamps, got shape {stamps.shape}")
    n = len(poses_cam) if num_scans is None else min(int(num_scans), len(poses_cam))
    digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in (poses_cam, tr, stamps))).hexdigest()
    writer = KittiWriter(Path(output_dir), seed, p, n, tr=tr, extra={
        "generator": "slam.simulation.along", "num_poses": len(poses_cam), "poses_sha256": digest})
    if writer.is_complete():
        log.info("reusing complete sequence in %s", writer.sequence_dir)
        return writer.sequence_dir
    poses_velo = geometry.change_frame(poses_cam, tr)
    world = build_world_along(poses_velo, p, seed)
    render = world.render_poses(poses_velo)
    writer.begin(stamps[:n], poses_cam[:n], frame="camera")
    write_kitti(writer.root / "poses" / "00_render.txt", velo_to_cam_poses(render[:n], tr))
    present = np.random.default_rng([seed, 3]).random(len(world.car_slots)) < p.car_occupancy
    scene, lidar, pose_at = LabelledScene([world.static, world.cars(present)]), Lidar(p), pose_track(stamps, render)
    return writer.write_scans(lambda k: lidar.scan(scene, pose_at, stamps[k], np.random.default_rng([seed, 1, k])),
                              progress)


def read_tr(path: Path, sequence: str | None = None) -> np.ndarray:
    """(4,4) Tr, Velodyne -> left camera, from a KITTI calib.txt (its `Tr:` line) or from a table of
    lines `SEQ r11 r12 ... r34` (3x4 row-major; '#' comments), taking the line of `sequence` (e.g. "08";
    needed when the table has several lines). Both are read by slam.datasets.kitti's parser."""
    from slam.datasets.kitti import parse_tr, tr_numbers

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "calibration file not found")
    lines = path.read_text().splitlines()
    numbers = tr_numbers(lines)
    if numbers is not None:
        return _rigid(path, parse_tr(path, numbers))
    table = {}
    for lineno, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) != 13:
            raise DataError(path, f"line {lineno}: expected a sequence id and 12 numbers, got {len(fields)} fields")
        table[fields[0].zfill(2)] = parse_tr(path, fields[1:], f"line {lineno}")
    if not table:
        raise DataError(path, "no 'Tr:' line and no 'SEQ r11 ... r34' lines")
    key = next(iter(table)) if sequence is None and len(table) == 1 else str(sequence).zfill(2)
    if key not in table:
        raise DataError(path, f"no Tr for sequence {sequence!r}; it has {', '.join(table)}")
    return _rigid(path, table[key])


def _rigid(path: Path, T: np.ndarray) -> np.ndarray:
    problem = geometry.rigid_problem(T, atol=1e-4)
    if problem is not None:
        raise DataError(path, f"Tr {problem}")
    return T
