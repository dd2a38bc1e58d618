"""Dynamic occupancy map (the paper's DOM): log-odds leaves around the robot, a motion update that
forgets faster when odometry is uncertain, free space from the rays, and an export of the occupied
leaves as a keyframe's dense local map.

Model (all parameters in `DomConfig`):

- Measurement update, as OctoMap's: every leaf holding a scan endpoint gains `log_odds_hit` once
  per scan; every stored leaf that a ray of the scan passed through gains `log_odds_miss`
  (negative); log-odds are clamped to [clamp_min, clamp_max].
- Free space is found projectively. The scan is binned into a range image (elevation x azimuth
  pixels, in the convention of loopclosure.semantics.range_image; see `RangeImage`) holding the
  nearest return per pixel; a leaf whose centre falls in a pixel, nearer than
  that pixel's nearest return R by more than `free_margin_m + free_margin_fraction * R`, was
  crossed by the rays of that pixel and nothing in it reflected. This gives, for the leaves we
  store, the set ray traversal would give (up to pixel resolution), at the cost of one projection
  per leaf instead of a walk per ray. The margin grows with range (`free_margin_fraction` of the
  pixel's return): at grazing incidence a beam that passes just above a ground leaf lands metres
  beyond it, and a pixel is taller than the gap between beams, so without it distant ground and
  walls would be carved away (OctoMap's ray casting has the same failure). Pixels with no return
  are unknown, as OctoMap treats rays without an endpoint. Leaves that were never hit are not
  stored: their log-odds would be <= 0, below any occupancy threshold, so they cannot change the
  export.
- Motion update, before each measurement update: every leaf's log-odds is multiplied by
  retain = max_retain ** (1 + (sigma / sigma_ref_m)^2), where sigma is the odometry's uncertainty
  for the step (KISS-ICP's adaptive correspondence threshold, metres: about three standard
  deviations of the deviation from its constant-velocity model). The scaling is applied lazily
  through one global factor, so it costs O(1) per scan.
- The map lives in the odometry frame and follows the robot: leaves farther than `extent_m`
  (horizontally) or outside [height_min_m, height_max_m] (vertically) from the current sensor
  are dropped, and so are leaves whose |log-odds| decayed below `prune_log_odds`.
- Each leaf keeps a running mean of the points that hit it (exported instead of the leaf centre,
  so registration sees surfaces, not a lattice) and a vote per semantic attribute, once per scan.

Storage: a dense int32 index over the extent, addressed modulo its size (a ring buffer, so moving
costs nothing), pointing into per-leaf arrays that grow by doubling and are compacted when many
leaves died. Everything is vectorised numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from loopclosure.semantics.attributes import UNKNOWN
from loopclosure.semantics.range_image import image_coordinates

NUM_ATTRIBUTES = UNKNOWN + 1
# per-leaf storage: integer key, log-odds / scale, mean of its points, hits (capped), live, last hit scan
_ARRAYS = {"_kx": np.int32, "_ky": np.int32, "_kz": np.int32, "_u": np.float64, "_px": np.float32,
           "_py": np.float32, "_pz": np.float32, "_hits": np.uint8, "_alive": bool, "_stamp": np.int32}


def retain_factor(sigma: float, max_retain: float, sigma_ref_m: float) -> float:
    """The motion update's log-odds factor for odometry uncertainty `sigma` (m):
    max_retain ** (1 + (sigma / sigma_ref_m)^2). The forgetting rate -log(retain) grows with the
    variance of the step: max_retain at sigma 0, max_retain^2 at sigma_ref_m, toward 0 beyond."""
    return float(max_retain ** (1.0 + (max(sigma, 0.0) / sigma_ref_m) ** 2))


@dataclass
class DomExport:
    """Occupied leaves: points (N,3) float64 in the requested frame, attributes (N,) uint8 by
    majority vote (None when no scan carried attributes), probability (N,) float32 occupancy."""

    points: np.ndarray
    attributes: np.ndarray | None
    probability: np.ndarray


class RangeImage:
    """Nearest return per (elevation, azimuth) pixel of one scan in its sensor frame.

    rows x cols pixels over the scan's own elevation span [el_min, el_max] and 360 degrees, laid out
    as the segmenter's range image (loopclosure.semantics.range_image.image_coordinates): row 0 at the
    top, column 0 looking backwards, azimuth decreasing to the right. Unlike it, directions outside
    the span lie outside the image (unknown), and the bins are measured from the opposite edges, from
    el_min up and from azimuth -pi on (as the DOM always has, so its maps are unchanged): see `pixels`.
    """

    def __init__(self, points: np.ndarray, rows: int, cols: int):
        self.rows, self.cols = rows, cols
        r, el, az = _spherical(points)
        self.el_min, self.el_max = (float(el.min()), float(el.max())) if len(el) else (0.0, 0.0)
        pix, ok = self.pixels(el, az)
        image = np.full(rows * cols, np.inf, dtype=np.float32)
        np.minimum.at(image, pix[ok], r[ok])
        # A direction between two beams falls in an empty row; give empty pixels the nearer of the
        # returns just above and below, so that leaves whose points lie on a beam that sits on a
        # row edge are not left unknown.
        image = image.reshape(rows, cols)
        if rows > 1:
            around = np.full_like(image, np.inf)
            around[1:] = image[:-1]
            np.minimum(around[:-1], image[1:], out=around[:-1])
            empty = np.isinf(image)
            image[empty] = around[empty]
        self.image = image.reshape(-1)

    def pixels(self, el: np.ndarray, az: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat pixel index (K,) of directions (elevation, azimuth; float32 rad) and whether it lies in
        the image.

        The explicit flip: `image_coordinates` of the mirrored directions (-el, -az) from the top
        -el_min measures each direction from the bottom edge (el - el_min) and from azimuth -pi
        (az + pi), exactly (negating is exact in floating point), so the bins are the DOM's own; bin
        (i, j) counted that way is pixel (rows-1-i, cols-1-j) of the convention. The topmost return
        falls in the top row, and azimuth pi in the first column (bins are clamped, not wrapped).
        """
        span = max(self.el_max - self.el_min, 1e-6)
        up, right = image_coordinates(-el, -az, -self.el_min, self.rows / span, self.cols)
        ok = (el >= self.el_min) & (el <= self.el_max)
        i = np.minimum(up.astype(np.int32), self.rows - 1)
        j = np.minimum(right.astype(np.int32), self.cols - 1)
        return (self.rows - 1 - i) * self.cols + (self.cols - 1 - j), ok

    def nearest(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(range of each point (K,) given by its sensor-frame coordinates, nearest return in its
        pixel (K,), inf where unknown)."""
        r, el, az = _spherical_xyz(*(np.asarray(v, dtype=np.float32) for v in (x, y, z)))  # as the image
        pix, ok = self.pixels(el, az)
        out = np.full(len(r), np.inf, dtype=np.float32)
        out[ok] = self.image[pix[ok]]
        return r, out


def _pow2(n: int) -> int:
    return 1 << int(np.ceil(np.log2(max(n, 1))))


def _spherical(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return _spherical_xyz(*(points[:, i].astype(np.float32) for i in range(3)))


def _spherical_xyz(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rho = np.sqrt(x * x + y * y)
    return np.sqrt(rho * rho + z * z), np.arctan2(z, rho), np.arctan2(y, x)


class DynamicOccupancyMap:
    """Log-odds leaves around the robot. `update` once per scan, `export` for a keyframe.

    leaf_size, extent_m, height_min_m, height_max_m: the grid (m). The remaining arguments are the
    model's (see the module docstring). `DomConfig` documents and validates them and is the one place
    of their defaults, so they have none here: `DynamicOccupancyMap(**DomConfig().model_dump())`.
    compact_fraction: storage is compacted when this share of the slots are dead.
    """

    def __init__(self, *, leaf_size: float, extent_m: float, height_min_m: float, height_max_m: float,
                 log_odds_hit: float, log_odds_miss: float, clamp_min: float, clamp_max: float,
                 occupancy_threshold: float, prune_log_odds: float, max_retain: float, sigma_ref_m: float,
                 free_margin_m: float, free_margin_fraction: float, image_rows: int, image_cols: int,
                 max_points: int | None, compact_fraction: float = 0.25):
        self.leaf = float(leaf_size)
        self.l_hit, self.l_miss = log_odds_hit, log_odds_miss
        self.clamp = (clamp_min, clamp_max)
        self.l_occupied = float(np.log(occupancy_threshold / (1.0 - occupancy_threshold)))
        self.prune = prune_log_odds
        self.max_retain, self.sigma_ref_m = max_retain, sigma_ref_m
        self.free_margin_m, self.free_margin_fraction = free_margin_m, free_margin_fraction
        self.image_rows, self.image_cols = image_rows, image_cols
        self.max_points = max_points
        self.compact_fraction = compact_fraction
        # the extent in leaves: |key - centre| < half horizontally, [z_lo, z_hi) vertically
        self._half = int(np.ceil(extent_m / self.leaf))
        self._z_lo, self._z_hi = int(np.floor(height_min_m / self.leaf)), int(np.ceil(height_max_m / self.leaf))
        # index dimensions: powers of two, so that the ring-buffer addressing is a bit mask
        dxy, dz = _pow2(2 * self._half - 1), _pow2(self._z_hi - self._z_lo)
        self._mask = (dxy - 1, dz - 1)
        self._shift = ((dxy * dz).bit_length() - 1, dz.bit_length() - 1)
        self._index = np.full(dxy * dxy * dz, -1, dtype=np.int32)
        self._n = 0
        for name, dtype in _ARRAYS.items():
            setattr(self, name, np.zeros(1 << 14, dtype))
        self._votes = np.zeros((1 << 14) * NUM_ATTRIBUTES, np.uint16)  # slot * NUM_ATTRIBUTES + attribute
        self._scale = 1.0
        self._has_attributes = False
        self.scans = 0

    # ----------------------------------------------------------------- state
    @property
    def num_leaves(self) -> int:
        return int(np.count_nonzero(self._alive[: self._n]))

    def log_odds(self) -> np.ndarray:
        """(L,) log-odds of the live leaves (order: storage)."""
        live = self._alive[: self._n]
        return self._u[: self._n][live] * self._scale

    # ---------------------------------------------------------------- update
    def update(self, T_world_scan: np.ndarray, points: np.ndarray, attributes: np.ndarray | None = None,
               sigma: float = 0.0) -> None:
        """Motion update for uncertainty `sigma` (m), then the measurement update with one scan:
        points (N,3) in its sensor frame at T_world_scan (4,4), optional (N,) uint8 attributes."""
        self.scans += 1
        self.motion_update(sigma)
        if self.max_points is not None and len(points) > self.max_points:  # a strided subset of the rays
            step = int(np.ceil(len(points) / self.max_points))
            points = points[::step]
            attributes = None if attributes is None else attributes[::step]
        points = np.asarray(points, dtype=np.float32)
        R = T_world_scan[:3, :3].astype(np.float32)
        t = T_world_scan[:3, 3].astype(np.float32)
        centre = np.floor(t / self.leaf).astype(np.int64)
        self._recentre(centre)
        if len(points) == 0:
            return
        image = RangeImage(points, self.image_rows, self.image_cols)
        free = self._free_leaves(image, R, t)
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        world = [R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3)]
        hit = self._hit_update(world, attributes, centre)
        self._stamp[hit] = self.scans
        free = free[self._stamp[free] != self.scans]  # a leaf hit in this scan is not also free
        self._u[free] += self.l_miss / self._scale
        self._clamp_and_prune()

    def motion_update(self, sigma: float) -> float:
        """Shrink every log-odds by retain_factor(sigma); returns the factor used."""
        a = retain_factor(sigma, self.max_retain, self.sigma_ref_m)
        self._scale *= max(a, 1e-12)
        if self._scale < 1e-150:  # renormalise before float64 runs out of range
            self._u[: self._n] *= self._scale
            self._scale = 1.0
        return a

    def _cells(self, kx: np.ndarray, ky: np.ndarray, kz: np.ndarray) -> np.ndarray:
        mxy, mz = self._mask
        return (((kx & mxy).astype(np.int64) << self._shift[0]) | ((ky & mxy).astype(np.int64) << self._shift[1])
                | (kz & mz))

    def _inside(self, kx: np.ndarray, ky: np.ndarray, kz: np.ndarray, centre: np.ndarray) -> np.ndarray:
        """Whether leaf keys lie in the extent around the leaf `centre` (3,) int."""
        h = self._half
        dz = kz - centre[2]
        return ((np.abs(kx - centre[0]) < h) & (np.abs(ky - centre[1]) < h)
                & (dz >= self._z_lo) & (dz < self._z_hi))

    def _recentre(self, centre: np.ndarray) -> None:
        n = self._n
        out = self._alive[:n] & ~self._inside(self._kx[:n], self._ky[:n], self._kz[:n], centre)
        if out.any():
            self._kill(np.flatnonzero(out))

    def _kill(self, slots: np.ndarray) -> None:
        self._alive[slots] = False
        cells = self._cells(self._kx[slots], self._ky[slots], self._kz[slots])
        mine = self._index[cells] == slots  # only clear cells that still point to these leaves
        self._index[cells[mine]] = -1

    def _free_leaves(self, image: RangeImage, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Slots of the live leaves that the scan's rays passed through."""
        cand = np.flatnonzero(self._alive[: self._n])
        dx, dy, dz = self._px[cand] - t[0], self._py[cand] - t[1], self._pz[cand] - t[2]
        local = [R[0, i] * dx + R[1, i] * dy + R[2, i] * dz for i in range(3)]  # R^T (p - t)
        r, nearest = image.nearest(*local)
        # an empty pixel (inf) is unknown: r < inf would call every leaf behind the sensor free
        return cand[np.isfinite(nearest) & (r < nearest * (1.0 - self.free_margin_fraction) - self.free_margin_m)]

    def _hit_update(self, world: list[np.ndarray], attributes: np.ndarray | None, centre: np.ndarray) -> np.ndarray:
        """Add one hit to the leaf of every point (world: x, y, z arrays), creating leaves; returns their slots."""
        inv_leaf = np.float32(1.0 / self.leaf)
        kx, ky, kz = (np.floor(c * inv_leaf).astype(np.int32) for c in world)
        inside = self._inside(kx, ky, kz, centre)
        if not inside.all():
            kx, ky, kz = kx[inside], ky[inside], kz[inside]
            world = [c[inside] for c in world]
            attributes = None if attributes is None else attributes[inside]
        cells = self._cells(kx, ky, kz)
        # One point per cell and scan: every point claims its cell in the index, the last claim
        # wins, and the index is restored. What follows then runs on leaves, not on points.
        slot = self._index[cells]
        order = np.arange(len(cells), dtype=np.int32)
        self._index[cells] = -2 - order
        rep = np.flatnonzero(self._index[cells] == -2 - order)
        self._index[cells] = slot
        kx, ky, kz, cells, slot = kx[rep], ky[rep], kz[rep], cells[rep], slot[rep]
        world = [c[rep] for c in world]
        attributes = None if attributes is None else attributes[rep]
        known = slot >= 0
        s = slot[known]
        known[known] = (self._kx[s] == kx[known]) & (self._ky[s] == ky[known]) & (self._kz[s] == kz[known]) \
            & self._alive[s]
        new = np.flatnonzero(~known)
        if len(new):  # cells are distinct now: one new leaf each, at its point
            uniq = cells[new]
            start = self._allocate(len(uniq))
            fresh = np.arange(start, start + len(uniq), dtype=np.int32)
            self._kx[fresh], self._ky[fresh], self._kz[fresh] = kx[new], ky[new], kz[new]
            self._px[fresh], self._py[fresh], self._pz[fresh] = (c[new] for c in world)
            for name in ("_u", "_hits", "_stamp"):
                getattr(self, name)[fresh] = 0
            self._alive[fresh] = True
            self._votes[start * NUM_ATTRIBUTES:(start + len(uniq)) * NUM_ATTRIBUTES] = 0
            old = self._index[uniq]
            self._alive[old[old >= 0]] = False  # a dead or out-of-extent leaf that had the cell
            self._index[uniq] = fresh
            slot[new] = fresh
        # one hit per leaf per scan, as OctoMap
        self._u[slot] += self.l_hit / self._scale
        hits = np.minimum(self._hits[slot], 15) + 1
        self._hits[slot] = hits
        w = np.float32(1.0) / hits.astype(np.float32)
        for arr, c in zip((self._px, self._py, self._pz), world):
            arr[slot] += (c - arr[slot]) * w  # running mean of (up to 16 of) its points
        if attributes is not None:
            self._has_attributes = True
            cell = slot.astype(np.int64) * NUM_ATTRIBUTES + attributes
            self._votes[cell] = np.minimum(self._votes[cell], 65534) + 1
        return slot

    def _allocate(self, count: int) -> int:
        cap = len(self._u)
        if self._n + count > cap:  # slots never move here (callers hold them); see _compact
            cap = max(2 * cap, self._n + count)
            for name in (*_ARRAYS, "_votes"):
                a = getattr(self, name)
                b = np.zeros(cap * (NUM_ATTRIBUTES if name == "_votes" else 1), a.dtype)
                b[: len(a)] = a
                setattr(self, name, b)
        start = self._n
        self._n += count
        return start

    def _compact(self) -> None:
        n = self._n
        keep = np.flatnonzero(self._alive[:n])
        m = len(keep)
        for name in _ARRAYS:
            a = getattr(self, name)
            a[:m] = a[keep]
        v = self._votes.reshape(-1, NUM_ATTRIBUTES)
        v[:m] = v[keep]
        self._alive[m:n] = False
        self._n = m
        # dead leaves' cells were cleared when they died; point the live ones at their new slots
        self._index[self._cells(self._kx[:m], self._ky[:m], self._kz[:m])] = np.arange(m, dtype=np.int32)

    def _clamp_and_prune(self) -> None:
        n = self._n
        L = self._u[:n] * self._scale
        np.clip(L, *self.clamp, out=L)
        self._u[:n] = L / self._scale
        dead = self._alive[:n] & (np.abs(L) < self.prune)
        if dead.any():
            self._kill(np.flatnonzero(dead))
        if n > (1 << 15) and n - np.count_nonzero(self._alive[:n]) > self.compact_fraction * n:
            self._compact()

    # ---------------------------------------------------------------- export
    def export(self, T_world_frame: np.ndarray, max_range: float | None = None, since_scan: int = 0) -> DomExport:
        """Occupied leaves (probability above occupancy_threshold) within max_range (m) of the
        frame's origin, last hit at scan number `since_scan` or later (`scans` counts updates from
        1), expressed in that frame (T_world_frame (4,4))."""
        n = self._n
        L = self._u[:n] * self._scale
        occ = np.flatnonzero(self._alive[:n] & (L > self.l_occupied) & (self._stamp[:n] >= since_scan))
        T_frame_world = np.linalg.inv(T_world_frame)
        pos = np.stack([self._px[occ], self._py[occ], self._pz[occ]], axis=1).astype(np.float64)
        pts = pos @ T_frame_world[:3, :3].T + T_frame_world[:3, 3]
        keep = np.ones(len(occ), bool) if max_range is None else np.einsum("ij,ij->i", pts, pts) < max_range**2
        occ, pts = occ[keep], pts[keep]
        attributes = None
        if self._has_attributes:
            votes = self._votes.reshape(-1, NUM_ATTRIBUTES)[occ]
            attributes = np.argmax(votes, axis=1).astype(np.uint8)
            attributes[votes.sum(axis=1) == 0] = UNKNOWN
        prob = (1.0 / (1.0 + np.exp(-L[occ]))).astype(np.float32)
        return DomExport(pts, attributes, prob)
