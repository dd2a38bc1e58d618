"""SE(3) helpers on 4x4 numpy arrays. A leaf module: imports nothing of ours."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4,4) or a stack (N,4,4) of rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def make(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """A (4,4) transform from a (3,3) rotation and a (3,) translation."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def rigid_problem(T: np.ndarray, atol: float = 1e-2) -> str | None:
    """What keeps T from being a rigid transform, in words, or None: (4,4), finite, a proper
    rotation orthonormal within `atol` (rounded text files pass at 1e-2), bottom row 0 0 0 1."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        return f"has shape {T.shape}, not (4, 4)"
    if not np.isfinite(T).all():
        return "is not finite"
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > atol or np.linalg.det(R) <= 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        return "is not a rigid transform (its rotation is not orthonormal, or its last row is not 0 0 0 1)"
    return None


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Copy of one (4,4) or a stack (N,4,4) of transforms with each rotation projected onto SO(3)
    (the nearest proper rotation): rounded text files and chained products drift off it."""
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    R = U @ Vt
    R[np.linalg.det(R) < 0] *= -1.0  # a reflection is no pose; keep the projection proper
    out = np.array(T, dtype=float, copy=True)
    out[..., :3, :3] = R
    return out


def rot_z(yaw: float) -> np.ndarray:
    """(3,3) rotation about +z by yaw radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) transform to (N,3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle(R: np.ndarray) -> float:
    """Angle in radians of a (3,3) rotation."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of inv(T_a) @ T_b."""
    E = inv(T_a) @ T_b
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def yaw_of(T: np.ndarray) -> float:
    """Heading (rotation about z) of a transform, radians."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


def to_xyz_quat(T: np.ndarray) -> np.ndarray:
    """(7,) x y z qx qy qz qw of a (4,4) transform."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # scalar last
    return np.concatenate([T[:3, 3], q])


def from_xyz_quat(v: np.ndarray) -> np.ndarray:
    """(4,4) transform from x y z qx qy qz qw (scalar last)."""
    v = np.asarray(v, dtype=float)
    return make(Rotation.from_quat(v[3:7]).as_matrix(), v[:3])


def to_kitti_rows(poses: np.ndarray) -> np.ndarray:
    """(N,12) KITTI rows (first three rows of each 4x4, row-major) from (N,4,4)."""
    return np.asarray(poses)[:, :3, :4].reshape(-1, 12)


def from_kitti_rows(rows: np.ndarray) -> np.ndarray:
    """(N,4,4) poses from (N,12) KITTI rows."""
    rows = np.asarray(rows, dtype=float).reshape(-1, 12)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def change_frame(poses: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """Express poses of frame a in frame b: T_b = inv(T_a_b) @ T_a @ T_a_b (e.g. KITTI cam -> velodyne with Tr)."""
    return inv(T_a_b) @ poses @ T_a_b


def se3_log(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(omega (3,), v (3,)) of a (4,4) rigid transform: T = exp([omega, v]) (Sophus's SE3 log)."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    th = float(np.linalg.norm(w))
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        V = np.eye(3) + 0.5 * W
    else:
        V = np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)
    return w, np.linalg.solve(V, T[:3, 3])


def exp_points(points: np.ndarray, a: np.ndarray, omega: np.ndarray, v: np.ndarray,
               then: np.ndarray | None = None) -> np.ndarray:
    """Each (N,3) point moved by its own exp(a_i [omega, v]) ((N,) scales of one twist), as
    Sophus's SE3::exp point by point, in closed form over columns (Rodrigues for the rotation,
    V(a omega) a v for the translation); then by the (4,4) `then` when given, in the same pass."""
    th = float(np.linalg.norm(omega))
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if th < 1e-6:  # first order: |a omega| < 1e-6 rad
        wxp = (omega[1] * z - omega[2] * y, omega[2] * x - omega[0] * z, omega[0] * y - omega[1] * x)
        cols = [points[:, j] + a * (v[j] + wxp[j]) for j in range(3)]
    else:
        k = omega / th
        phi = a * th
        c, s = np.cos(phi), np.sin(phi)
        kdp = k[0] * x + k[1] * y + k[2] * z
        kxp = (k[1] * z - k[2] * y, k[2] * x - k[0] * z, k[0] * y - k[1] * x)
        u1 = np.cross(omega, v) / th**2  # V(a omega) a v = a v + (1 - cos phi) u1 + (phi - sin phi) u2
        u2 = np.cross(omega, np.cross(omega, v)) / th**3
        cols = [c * points[:, j] + s * kxp[j] + (1 - c) * (k[j] * kdp + u1[j]) + a * v[j] + (phi - s) * u2[j]
                for j in range(3)]
    out = np.empty((len(points), 3))
    R, t = (np.eye(3), np.zeros(3)) if then is None else (then[:3, :3], then[:3, 3])
    for i in range(3):  # column-wise: no (N,3) @ (3,3) matmul, no second (N,3) temporary
        out[:, i] = R[i, 0] * cols[0] + R[i, 1] * cols[1] + R[i, 2] * cols[2] + t[i]
    return out


def interpolate_poses(T_a: np.ndarray, T_b: np.ndarray, alphas: np.ndarray) -> np.ndarray:
    """(K,4,4) poses between T_a (alpha 0) and T_b (alpha 1): slerp on rotation, linear on translation."""
    from scipy.spatial.transform import Slerp

    rots = Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]]))
    R = Slerp([0.0, 1.0], rots)(np.clip(alphas, 0.0, 1.0)).as_matrix()
    out = np.tile(np.eye(4), (len(alphas), 1, 1))
    out[:, :3, :3] = R
    out[:, :3, 3] = (1 - alphas)[:, None] * T_a[:3, 3] + alphas[:, None] * T_b[:3, 3]
    return out


def blend(T_a: np.ndarray, T_b: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(N,4,4) element-wise interpolation of (N,4,4) stacks: rotation along the geodesic from
    R_a to R_b, translation linear; alpha (N,) in [0, 1] (0 gives T_a)."""
    rel = Rotation.from_matrix(np.swapaxes(T_a[:, :3, :3], 1, 2) @ T_b[:, :3, :3]).as_rotvec()
    out = np.tile(np.eye(4), (len(T_a), 1, 1))
    out[:, :3, :3] = T_a[:, :3, :3] @ Rotation.from_rotvec(rel * alpha[:, None]).as_matrix()
    out[:, :3, 3] = (1 - alpha)[:, None] * T_a[:, :3, 3] + alpha[:, None] * T_b[:, :3, 3]
    return out


def voxel_downsample(points: np.ndarray, voxel: float, *extras: np.ndarray | None,
                     rows: np.ndarray | None = None) -> tuple:
    """Keep the first point of every occupied voxel of edge `voxel` (m).

    Returns (points_kept, *extras_kept, kept_indices); `extras` are per-point arrays (or None)
    filtered the same way. rows: only these rows of `points` (indices in order, or a mask) take part, as
    if `points[rows]` were given, but the kept indices are rows of `points` (a crop then costs
    no (N,3) copy). The kept points come in voxel order (x, then y, then z).
    """
    if rows is None:
        rows = slice(None)
    elif (rows := np.asarray(rows)).dtype == bool:
        rows = np.flatnonzero(rows)
    if not isinstance(rows, slice) and len(rows) == 0:
        return (points[:0], *(None if e is None else e[:0] for e in extras), np.zeros(0, dtype=np.int64))
    if len(points) == 0:
        return (points, *extras, np.zeros(0, dtype=np.int64))
    # voxel keys column by column, from the lowest occupied voxel: the (N,3) floor and the
    # axis-0 reductions numpy would do over rows (an inner length of 3) cost more than 1-D passes
    keys, spans = [], []
    for i in range(3):
        k = np.floor(points[rows, i] / voxel)
        k -= k.min()
        keys.append(k)
        spans.append(int(k.max()) + 1)
    volume = spans[0] * spans[1] * spans[2]
    if volume >= 2**63:  # no flat key fits: rows of keys (never for a map or a scan)
        idx = np.unique(np.stack(keys, axis=1), axis=0, return_index=True)[1]
    else:
        # int32 keys: half the bytes to sort (a local map's or a scan's span fits)
        x, y, z = (k.astype(np.int32 if volume < 2**31 else np.int64) for k in keys)
        flat = (x * spans[1] + y) * spans[2] + z
        # np.unique(flat, return_index=True) minus its stable sort: an unstable sort, then the smallest
        # index of each run of equal keys (the same points, in the same voxel order)
        order = np.argsort(flat)
        ordered = flat[order]
        starts = np.flatnonzero(np.concatenate(([True], ordered[1:] != ordered[:-1])))
        idx = np.minimum.reduceat(order, starts)
    if not isinstance(rows, slice):
        idx = rows[idx]
    return (points[idx], *(None if e is None else e[idx] for e in extras), idx)


_TRIU6 = np.triu_indices(6)


def triu_text(M: np.ndarray) -> str:
    """A symmetric (6,6) matrix as text: its upper triangle, row-major, 21 numbers (loops.csv's and
    odometry_edges.csv's `information` cells)."""
    return " ".join(f"{v:.6g}" for v in np.asarray(M)[_TRIU6])


def from_triu_text(text: str) -> np.ndarray:
    """The symmetric (6,6) matrix of a `triu_text` string; ValueError unless 21 finite numbers."""
    values = np.array(text.split(), dtype=float)
    if values.shape != (21,) or not np.isfinite(values).all():
        raise ValueError("expected 21 finite numbers")
    M = np.zeros((6, 6))
    M[_TRIU6] = values
    return M + np.triu(M, 1).T
