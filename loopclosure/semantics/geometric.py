"""The "geometric" segmenter: attributes of an unlabelled scan or local map from its shape alone.

1. Ground: points less than `ground_band` m above the local ground (`GroundModel`: Patchwork++ on
   a subsample, then a ground height per 1 m column), except in rough `cell` columns (on by
   default, `ground_roughness`): where the heights of a column's ground-band points spread more
   than that (standard deviation), they are low vegetation Patchwork++ took for ground, and join
   the points above it. Roads, pavements and grass are flat within a few centimetres.
2. The others go into `cell` x `cell` xy columns, each marked with the height bands above the
   ground that it holds. Connected columns holding points below 1.8 m are candidate objects;
   car-sized ones (see `_car_cells`) are DYNAMIC up to 1.8 m, so a crown over a parked car keeps
   its own class.
3. Connected columns of what is left: long components that mostly reach down to the lowest band
   and up to the top of the view (a HDL-64E sees nothing above +2 degrees, so a 20 m facade 10 m
   away shows only its lowest 2 m) are STRUCTURE; the rest (poles, trunks, crowns, fences, hedges,
   signs) is OBJECT. With `wall_normal_z` set, structure points whose 1 m patch is not a vertical
   surface (its normal's |z| above it) are OBJECT too: hedges and tree lines are long and high, not
   flat. Off by default (its trade-off, real scans against synthetic maps: docs/results.md).
4. Porosity (on by default, `porous_share`; needs the cloud's view, the single sweep seen from
   its origin: a scan is its own, a local map has its keyframe's scan, `LocalMap.view`): STRUCTURE
   points of 2 m columns where the beams passed through become OBJECT. A point is porous when a
   beam just above or below it in the view went on more than `porous_gap` of its range beyond it;
   walls stop beams, vegetation, fences and railings let them through. A column is porous when
   more than porous_share of its structure points' neighbouring beams went on (see `porosity`).
   `segment(points)` takes the points as one sweep (a scan); a map without a view (a DOM map)
   passes an empty one (`LocalMap.segmenter_view`), and then there is no porosity test.
Points more than 1 m below the ground are UNKNOWN.

The sensor (loopclosure/semantics/sensor.py): its height above the ground (Patchwork++'s seeds,
the clearance of the direction search) and the top of its vertical field of view (the top of the
view over a column) come from the arguments, else from the clouds (the dominant low plane and
elevation percentiles, as running values per segmenter; the reference HDL-64E values 1.73 m and +2
degrees when the estimates are near them). A cloud whose ground plane is tilted more than
`level_tilt_deg` (a handheld sensor) is turned level before it is segmented. So a handheld Livox
Avia (+-35 degrees, 0.5-1.5 m up) or an Ouster OS1 (+-16..22 degrees) needs no settings. The top
of the view is one elevation for every azimuth: for a forward-looking circular view it is the
top at the centre (columns at its sides reach it less often).

All of it is vectorised numpy/scipy, so it runs on every keyframe map of a SLAM run (timed by
slam/bench/segmentation_iou.py; slam/bench/sensor_estimation.py compares fixed and estimated
sensor values on real scans). The default thresholds were tuned on synthetic sequence 2000 (scans
and 5-scan maps).
"""
from __future__ import annotations

import numpy as np

from loopclosure.semantics.attributes import DYNAMIC, GROUND, OBJECT, STRUCTURE, UNKNOWN
from loopclosure.semantics.grid import Grid
from loopclosure.semantics.ground import GroundModel
from loopclosure.semantics.sensor import REFERENCE_HEIGHT_M, SensorModel, SensorState, levelling_rotation

_BANDS = (1.0, 1.8, 2.6, 4.0)  # upper edges (m above ground) of the height bands above the ground band
_LOW, _ABOVE_CAR, _TALL = 2, 2, 3  # bands < _LOW: car body; band _ABOVE_CAR: over a car roof; >= _TALL: tall
_GROUND_BLOCK = 2  # ground columns are 2 x 2 object columns
_POROUS_SAMPLES = 16_000  # structure points whose porosity is measured, at most (evenly spread)


class GeometricSegmenter:
    """sensor_height_m: the sensor's height above the ground (None: estimated); vertical_fov_deg:
    (lowest, highest) beam elevation (None: estimated), whose top gives the highest point that the
    sensor can see over each column; level_tilt_deg: clouds whose ground is tilted more than this
    are levelled first (None: never); sensor_window: clouds in the running estimates (see
    `SensorModel`); radius (m) bounds the grid; ground_points: how many points Patchwork++ sees at
    most; align_step_deg: resolution of the dominant-direction search (0: off, the grid stays on the
    sensor's axes); wall_normal_z: STRUCTURE patches whose normal has a larger |z| become OBJECT
    (None: off); other lengths are metres. `sensor` holds the estimates, `state` the values the
    latest cloud was segmented with."""

    name = "geometric"

    def __init__(self, sensor_height_m: float | None = None, vertical_fov_deg: tuple[float, float] | None = None,
                 level_tilt_deg: float | None = 5.0, sensor_window: int = 9, radius: float = 80.0,
                 cell: float = 0.5, ground_band: float = 0.2, car_length: tuple[float, float] = (2.0, 6.5),
                 car_max_width: float = 3.5, structure_height: float = 4.0, structure_length: float = 4.0,
                 ceiling_margin: float = 0.35, wall_reach: float = 0.2, wall_high: float = 0.3,
                 ground_points: int = 15_000, align_step_deg: float = 5.0, wall_normal_z: float | None = None,
                 porous_share: float | None = 0.01, porous_gap: float = 0.1,
                 ground_roughness: float | None = 0.06):
        self.sensor = SensorModel(sensor_height_m, vertical_fov_deg, window=sensor_window)
        self.level_tilt_deg = level_tilt_deg
        self.state: SensorState | None = None
        self.ground = GroundModel(sensor_height=REFERENCE_HEIGHT_M, max_points=ground_points)
        self.radius, self.cell, self.ground_band = radius, cell, ground_band
        self.align_step_deg = align_step_deg
        self.wall_normal_z = wall_normal_z
        self.porous_share, self.porous_gap = porous_share, porous_gap
        self.ground_roughness = ground_roughness
        self.car_length, self.car_max_width = car_length, car_max_width
        self.structure_height, self.structure_length = structure_height, structure_length
        self.wall_reach, self.wall_high = wall_reach, wall_high
        # the margin covers the 0.3 m voxels of a local map, which keep one point per voxel, not the top
        self.ceiling_margin = ceiling_margin
        self._ceilings: dict[tuple[int, float], np.ndarray] = {}

    def segment(self, points: np.ndarray, labels: np.ndarray | None = None,
                view: np.ndarray | None = None) -> np.ndarray:
        """Attributes (N,) of points (N,3) in the sensor frame; view: the single sweep (M,3) taken
        from the same origin for the porosity test (a local map: its keyframe's scan); None: the
        points are one sweep themselves (a scan); empty (0,3): none is known, no porosity test."""
        own_view = view is None or view is points
        points = np.ascontiguousarray(points, dtype=np.float32)
        view = points if own_view else view
        out = np.full(len(points), GROUND, dtype=np.uint8)
        if len(points) == 0:
            return out
        seen = points  # as the sensor saw them (its origin), before any levelling or turning
        self.state = state = self.sensor.update(points, need_plane=self.level_tilt_deg is not None)
        plane, tilt = state.plane, self.level_tilt_deg
        if tilt is not None and plane is not None and plane.tilt_deg > tilt:
            points = points @ levelling_rotation(plane.normal).T.astype(np.float32)
        points = self._align(points, state.height_m)
        grid = Grid.covering(points, self.cell, self.radius, step=4 * self.cell * _GROUND_BLOCK)
        ij = grid.ij(points)
        h = self.ground.height(points, ij // _GROUND_BLOCK, grid.coarser(_GROUND_BLOCK),
                               sensor_height=state.height_m)
        out[h < -1.0] = UNKNOWN
        if self.ground_roughness is not None:
            h = self._rough_ground(h, grid.flat(ij))
        above = np.flatnonzero(h >= self.ground_band)
        if len(above):
            cells = grid.flat(ij[above])
            out[above] = self._classify_above(points[above, 2], h[above], cells, grid, state.fov_deg[1])
            if self.wall_normal_z is not None:
                self._unflat_walls(points[above], h[above], cells, grid, out[above], above, out)
            if self.porous_share is not None and len(view):
                self._porous_columns(view, seen, ij, grid, out)
        return out

    def _rough_ground(self, h: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """h (N,) with the ground-band points (-0.5 m <= h < ground_band) of rough columns (cells (N,),
        flat indices of the `cell` columns; at least 5 such points whose heights spread more
        than ground_roughness m, standard deviation) lifted above the band: Patchwork++ takes low
        bushes and the foot of a hedge for ground, and the column's ground height then runs through
        them; a road, a pavement, grass are flat within a few centimetres of it."""
        band = np.flatnonzero((h >= -0.5) & (h < self.ground_band))
        c, hb = cells[band], h[band].astype(np.float64)
        n = np.bincount(c)[c]  # per band point (so n >= 1): its column's count, then mean and variance
        mean = np.bincount(c, weights=hb)[c] / n
        var = np.bincount(c, weights=hb * hb)[c] / n - mean * mean
        rough = band[(n >= 5) & (var > self.ground_roughness ** 2)]
        h = h.copy()
        h[rough] = np.maximum(h[rough], 0.0) + self.ground_band
        return h

    def _porous_columns(self, view: np.ndarray, points: np.ndarray, ij: np.ndarray, grid: Grid,
                        out: np.ndarray) -> None:
        """STRUCTURE points in out of 2 m columns (blocks of 4 x 4 cells of grid; ij (N,2) the
        points' cells) where more than porous_share of the structure points are porous
        (`porosity` of points (N,3) in view's (M,3) range image, both in the sensor frame) become
        OBJECT."""
        s = np.flatnonzero(out == STRUCTURE)
        if len(s) == 0:
            return
        columns = grid.coarser(4)
        block = columns.flat(ij[s] // 4)
        sample = np.arange(0, len(s), max(1, len(s) // _POROUS_SAMPLES))  # a share needs no more
        n = np.bincount(block[sample], minlength=columns.size ** 2)
        queries = s[sample] if view is points else points[s[sample]]  # a scan is its own view
        porous = np.bincount(block[sample], weights=porosity(view, queries, self.porous_gap), minlength=len(n))
        out[s[porous[block] > self.porous_share * np.maximum(n[block], 1)]] = OBJECT

    def _unflat_walls(self, points: np.ndarray, h: np.ndarray, cells: np.ndarray, grid: Grid,
                      attrs: np.ndarray, index: np.ndarray, out: np.ndarray) -> None:
        """STRUCTURE points whose patch (a 1 m column x 0.5 m of height above the ground, at least 4
        points) is not a vertical surface (normal |z| above wall_normal_z) become OBJECT in out
        (at rows index): a hedge or a tree line is as long and high as a facade, not as flat."""
        s = np.flatnonzero(attrs == STRUCTURE)
        if len(s) < 4:
            return
        row, col = np.divmod(cells[s], grid.size)
        key = ((row // 2) * grid.size + col // 2) * 64 + np.clip(h[s] / 0.5, 0, 63).astype(np.int64)
        _, inv = np.unique(key, return_inverse=True)
        inv = inv.reshape(-1)
        n = np.bincount(inv).astype(np.float64)
        p = points[s].astype(np.float64)
        d = p - np.stack([np.bincount(inv, weights=p[:, a]) for a in range(3)], 1)[inv] / n[inv, None]
        C = np.empty((len(n), 3, 3))
        for a in range(3):
            for b in range(a, 3):
                C[:, a, b] = C[:, b, a] = np.bincount(inv, weights=d[:, a] * d[:, b]) / n
        not_wall = n >= 4  # patches with a normal, then those whose normal is not horizontal
        normal = np.linalg.eigh(C[not_wall].astype(np.float32) + np.float32(1e-9) * np.eye(3, dtype=np.float32))[1][:, :, 0]
        not_wall[not_wall] = np.abs(normal[:, 2]) > self.wall_normal_z
        out[index[s[not_wall[inv]]]] = OBJECT

    def _align(self, points: np.ndarray, sensor_height: float) -> np.ndarray:
        """The points turned about z so that the dominant wall direction runs along a grid axis.

        Columns are square cells, so the components (and their errors) of a street depend on how it
        lies on the grid; turning every cloud to its dominant direction (the candidate yaw whose
        occupancy has the fewest cells: aligned walls fill fewest) makes the segmentation of a
        place the same whatever the heading of the sensor."""
        if self.align_step_deg <= 0:
            return points
        sample = points[points[:, 2] > -sensor_height + 1.0]  # clear of the ground
        if len(sample) < 50:
            return points
        sample = sample[:: max(1, len(sample) // 3000), :2].astype(np.float64)
        angles = np.radians(np.arange(0.0, 90.0, self.align_step_deg))
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]  # all candidates at once: (A, K)
        i = np.floor((sample[:, 0] * c + sample[:, 1] * s) / self.cell).astype(np.int64)
        j = np.floor((sample[:, 1] * c - sample[:, 0] * s) / self.cell).astype(np.int64)
        keys = np.sort((i * (4 * int(self.radius / self.cell) + 8) + j).astype(np.int32), axis=1)  # int32 sorts faster
        counts = 1 + np.count_nonzero(np.diff(keys, axis=1), axis=1)  # occupied cells per candidate
        a = angles[int(np.argmin(counts))]
        if a == 0.0:
            return points
        c, s = np.cos(a), np.sin(a)
        turned = points.copy()
        turned[:, 0], turned[:, 1] = points[:, 0] * c + points[:, 1] * s, points[:, 1] * c - points[:, 0] * s
        return turned

    def _ceiling(self, grid: Grid, fov_up_deg: float) -> np.ndarray:
        """(C,) sensor-frame z of the highest beam (at fov_up_deg) over each column, less the margin."""
        key = (grid.size, fov_up_deg)
        if key not in self._ceilings:
            if len(self._ceilings) > 16:  # a sensor whose estimate moves: keep the cache small
                self._ceilings.clear()
            x, y = grid.centres(np.arange(grid.size**2))
            tan_up = np.tan(np.radians(fov_up_deg))
            self._ceilings[key] = (np.hypot(x, y) * tan_up - self.ceiling_margin).astype(np.float32)
        return self._ceilings[key]

    def _classify_above(self, z: np.ndarray, h: np.ndarray, cells: np.ndarray, grid: Grid,
                        fov_up_deg: float) -> np.ndarray:
        """Attributes (K,) of points at sensor-frame z (K,), h (K,) m above the ground, in columns
        cells (K,), seen by a sensor whose highest beam is at fov_up_deg."""
        band = np.searchsorted(np.asarray(_BANDS, dtype=h.dtype), h).astype(np.uint8)
        bits = np.zeros(grid.size**2, dtype=np.uint8)  # bit b set: the column has points in band b
        for b in range(len(_BANDS) + 1):
            bits[cells[band == b]] |= np.uint8(1 << b)  # duplicates write the same value
        # a column is high when it reaches structure_height or (nearly) the top of the view there
        top_h, top_z = np.zeros(len(bits), np.float32), np.full(len(bits), -np.inf, np.float32)
        np.maximum.at(top_h, cells, h)
        np.maximum.at(top_z, cells, z)
        high = (top_h >= self.structure_height) | (top_z >= self._ceiling(grid, fov_up_deg))
        low = band < _LOW
        is_car = self._car_cells(bits, cells[low], h[low], grid)
        is_car &= (bits & (1 << _ABOVE_CAR)) == 0  # a pole or trunk beside a car stays static
        car_point = low & is_car[cells]
        bits[is_car] &= np.uint8(0xFF ^ ((1 << _LOW) - 1))  # keeps what stands above a car (a crown)
        out = self._static_cells(bits, high, grid)[cells]
        out[car_point] = DYNAMIC
        return out

    def _car_cells(self, bits: np.ndarray, cells: np.ndarray, h: np.ndarray, grid: Grid) -> np.ndarray:
        """(C,) bool: columns of car-like components of the low occupancy (points h (L,) < 1.8 m in
        columns cells (L,)): an oriented footprint of car size at least two columns wide, little
        above the roof line or tall, and a car body's mean height (a low crown is higher)."""
        comp = _Components(bits & ((1 << _LOW) - 1), grid)
        if comp.n == 0:
            return np.zeros(len(bits), bool)
        length, width = comp.extents()
        above = comp.fraction(bits & (1 << _ABOVE_CAR))
        tall = comp.fraction(bits >> _TALL)
        pid = comp.lab[cells] - 1
        mean_h = np.bincount(pid, weights=h, minlength=comp.n) / np.maximum(np.bincount(pid, minlength=comp.n), 1)
        lo, hi = self.car_length
        car = ((length >= lo) & (length <= hi) & (width >= 2 * grid.cell) & (width <= self.car_max_width)
               & (above < 0.15) & (tall < 0.5) & (mean_h >= 0.5) & (mean_h <= 1.25))
        return comp.per_cell(car)

    def _static_cells(self, bits: np.ndarray, high: np.ndarray, grid: Grid) -> np.ndarray:
        """(C,) uint8 STRUCTURE or OBJECT per column from the components of what is left."""
        comp = _Components(bits, grid)
        out = np.full(len(bits), OBJECT, dtype=np.uint8)
        if comp.n == 0:
            return out
        length, _ = comp.extents()
        wall = ((length >= self.structure_length) & (comp.fraction(bits & 1) >= self.wall_reach)
                & (comp.fraction(high) >= self.wall_high))
        out[comp.per_cell(wall)] = STRUCTURE
        return out


def porosity(view: np.ndarray, queries: np.ndarray, gap: float = 0.1, azimuth_bins: int = 1024,
             elevation_deg: float = 0.45, rows: int | None = None) -> np.ndarray:
    """(K,) share of the beams beside each of queries (K,3) (or (K,) indices of view's points)
    that went on: of the occupied cells within `rows` above and below a query's cell, in the same
    column, of the range image of view (N,3) (a single sweep seen from the origin, the sensor; any
    one range per elevation_deg x 360/azimuth_bins deg cell), those whose range is more than
    max(gap * r, 0.3 m) beyond the query's r. A beam passed the point and went on: vegetation,
    fences and railings let beams through, walls stop them. Vertical neighbours only: along a
    wall at grazing incidence the range grows fast with azimuth, not with elevation. rows None:
    from the view's beam spacing (`beam_rows`; 2 for a HDL-64E, 4 for a HDL-32E). Queries may be
    other points than the view's (a local map's, in the frame of the keyframe whose scan is the
    view): a point another scan saw where the view's beams passed is porous too. The image's rows
    are bins of sin(elevation), not of elevation as range_image.image_coordinates lays them out."""
    width = azimuth_bins
    row_v, col_v, r_v = _range_cells(view, width, elevation_deg)
    rows = beam_rows(row_v, col_v) if rows is None else rows
    pixel_v = row_v * width + col_v
    if queries.ndim == 1:  # points of the view itself
        pixel_q, r_q = pixel_v[queries], r_v[queries]
    else:
        row_q, col_q, r_q = _range_cells(queries, width, elevation_deg)
        pixel_q = row_q * width + col_q
    pad = rows * width  # empty rows below the lowest and above the highest cell
    image = np.full(int(max(pixel_v.max(initial=0), pixel_q.max(initial=0))) + 2 * pad + width, -np.inf, np.float32)
    image[pixel_v + pad] = r_v  # empty cells stay -inf: never beyond
    beyond = r_q + np.maximum(np.float32(gap) * r_q, np.float32(0.3))
    behind, occupied = np.zeros(len(r_q), np.float32), np.zeros(len(r_q), np.float32)
    for d in range(-rows, rows + 1):
        if d:
            v = image[pixel_q + (pad + d * width)]
            occupied += v > -np.inf
            behind += v > beyond
    return behind / np.maximum(occupied, 1)


def beam_rows(row: np.ndarray, col: np.ndarray, every: int = 8) -> int:
    """Image rows to look up and down so that a neighbouring beam is in reach: the beam spacing
    in rows (the lower quartile of the gaps between occupied cells down a column, over every
    `every`-th column; cells row, col (N,); a thinned sweep has larger gaps, not smaller) plus
    one, at least 2, at most 12."""
    some = col % every == 0
    occupied = np.zeros((int(col.max(initial=0)) // every + 1, int(row.max(initial=0)) + 1), bool)
    occupied[col[some] // every, row[some]] = True
    c, r = np.nonzero(occupied)  # column by column, rows ascending
    gaps = np.diff(r)[c[1:] == c[:-1]]
    spacing = int(np.percentile(gaps, 25)) if len(gaps) else 1
    return int(np.clip(spacing + 1, 2, 12))


def _range_cells(points: np.ndarray, width: int, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, column, range) (N,) of points (N,3) in a range image `width` columns wide whose rows
    are elevation_deg apart (sin of the elevation, so exact near the horizon)."""
    points = np.asarray(points, dtype=np.float32)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    r = np.sqrt(x * x + y * y + z * z)
    col = np.minimum(((np.arctan2(y, x) + np.float32(np.pi)) * np.float32(width / (2 * np.pi))).astype(np.int32),
                     width - 1).astype(np.int64)
    sin_el = z / np.maximum(r, np.float32(1e-6))
    row = ((sin_el + np.float32(1)) * np.float32(1 / np.radians(elevation_deg))).astype(np.int64)
    return row, col, r


class _Components:
    """8-connected components of the non-zero columns of occupancy (C,) over a Grid, with statistics."""

    def __init__(self, occupied: np.ndarray, grid: Grid):
        from scipy import ndimage

        lab, self.n = ndimage.label(occupied.reshape(grid.size, grid.size) > 0, structure=np.ones((3, 3), bool))
        self.lab = lab.ravel()
        self.cells = np.flatnonzero(self.lab)
        self.id = self.lab[self.cells] - 1
        self.size = np.bincount(self.id, minlength=self.n)
        self.grid = grid

    def fraction(self, flag: np.ndarray) -> np.ndarray:
        """(n,) share of each component's columns where flag (C,) is non-zero."""
        return np.bincount(self.id, weights=flag[self.cells] > 0, minlength=self.n) / self.size

    def per_cell(self, flag: np.ndarray) -> np.ndarray:
        """(C,) bool: columns whose component has flag (n,) set."""
        return np.concatenate([[False], flag])[self.lab]

    def extents(self) -> tuple[np.ndarray, np.ndarray]:
        """(length, width) (n,) metres of each component along its principal axes (plus one cell)."""
        x, y = self.grid.centres(self.cells)
        dx, dy = x - self._mean(x)[self.id], y - self._mean(y)[self.id]
        theta = 0.5 * np.arctan2(2 * self._mean(dx * dy), self._mean(dx * dx) - self._mean(dy * dy))
        c, s = np.cos(theta)[self.id], np.sin(theta)[self.id]
        a, b = dx * c + dy * s, dy * c - dx * s
        return self._span(a) + self.grid.cell, self._span(b) + self.grid.cell

    def _span(self, v: np.ndarray) -> np.ndarray:
        """(n,) max - min of each component's values v (one per column of the component)."""
        top, bottom = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        np.maximum.at(top, self.id, v)
        np.minimum.at(bottom, self.id, v)
        return top - bottom

    def _mean(self, v: np.ndarray) -> np.ndarray:
        return np.bincount(self.id, weights=v, minlength=self.n) / self.size
