"""Pose covariances in GTSAM's convention: tangent order rotation (rad) first, then translation (m),
right perturbation (T_true = T Exp(xi), the body frame's, as a BetweenFactor's noise); moved between
frames with the adjoint and compounded along a chain of steps. Pure numpy, no I/O: the odometry
(external.py, edges.py) builds on it.
"""
from __future__ import annotations

import numpy as np

from slam import geometry

COV_FLOOR = 1e-8  # eigenvalue floor of a step covariance (rad^2, m^2): keeps its inverse finite
_PSD_TOL = 1e-6  # a pose covariance may dip this far below zero (relative to its largest eigenvalue)


def adjoint(T: np.ndarray) -> np.ndarray:
    """(...,6,6) adjoint of (...,4,4) poses, GTSAM order: [[R, 0], [t^ R, R]], so that
    T Exp(xi) T^-1 = Exp(Ad(T) xi) (gtsam.Pose3.AdjointMap)."""
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    hat = np.zeros(t.shape[:-1] + (3, 3))
    hat[..., 0, 1], hat[..., 0, 2], hat[..., 1, 2] = -t[..., 2], t[..., 1], -t[..., 0]
    hat = hat - np.swapaxes(hat, -1, -2)
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = A[..., 3:, 3:] = R
    A[..., 3:, :3] = hat @ R
    return A


def transport_covariance(cov: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Ad(T) cov Ad(T)^T: the covariance of Ad(T) xi; e.g. T = T_base_lidar^-1 moves a body
    covariance of the base to the LiDAR (T_world_lidar = T_world_base T_base_lidar)."""
    A = adjoint(T)
    return A @ cov @ np.swapaxes(A, -1, -2)


def body_covariance(cov_parent: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(M,6,6) body-frame (right-perturbation) covariances of the poses T_parent_body (M,4,4) from
    their ROS pose covariances, already in GTSAM order (rosbag.ros_covariance) but in the header
    (parent) frame: ROS perturbs R' = Exp(dtheta) R, t' = t + dt with dtheta, dt in the parent
    frame, which is T' = T Exp(xi) for xi = (R^T dtheta, R^T dt): Ad of the rotation R^T."""
    R_inv = np.zeros_like(np.asarray(poses, dtype=float))
    R_inv[..., :3, :3] = np.swapaxes(poses[..., :3, :3], -1, -2)
    R_inv[..., 3, 3] = 1.0
    return transport_covariance(cov_parent, R_inv)


def relative_covariance(T_a: np.ndarray, cov_a: np.ndarray, T_b: np.ndarray, cov_b: np.ndarray,
                        floor: float = COV_FLOOR) -> np.ndarray:
    """Covariance of T_a^-1 T_b from the body covariances of T_a and T_b, taken independent:
    Ad(T_b^-1 T_a) cov_a Ad(..)^T + cov_b, symmetrised, eigenvalues at least `floor`. Batched."""
    C = transport_covariance(cov_a, geometry.inv(T_b) @ T_a) + cov_b
    C = 0.5 * (C + np.swapaxes(C, -1, -2))
    w, V = np.linalg.eigh(C)
    return (V * np.maximum(w, floor)[..., None, :]) @ np.swapaxes(V, -1, -2)


def compound_covariance(cov_ab: np.ndarray, T_bc: np.ndarray, cov_bc: np.ndarray) -> np.ndarray:
    """Covariance of T_ab T_bc, independent steps: Ad(T_bc^-1) cov_ab Ad(T_bc^-1)^T + cov_bc."""
    return transport_covariance(cov_ab, geometry.inv(T_bc)) + cov_bc
