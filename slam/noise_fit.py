"""The pose graph's noise scales, fitted from the run's own loops.

The odometry edges' stated noise (the fixed model, the drift model, a registration's Hessian) is a
guess made before the run; the accepted loops measure it. A loop from keyframe m to q measures
T_m_q, which the odometry chain predicts: under the stated noise the residual
e = Log(T_odo_m_q^-1 T_loop) (GTSAM's tangent, rotation first, in q's frame) has covariance

    S = s_rot A + s_trans B + s_loop L

where A and B are the chain's compounded rotation and translation covariances (each edge's blocks
carried to q with the adjoint, so heading noise grows into position with the lever arm) and L is the
loop's own covariance. The scales are the maximum of the residuals' likelihood, each loop
taken on its own (a composite likelihood: loops that share a stretch of odometry are not
independent, which leaves the estimate consistent but counts such stretches more than once). The
first fit is a Student t, so a few wrong loops cannot inflate the scales; then loops whose chi2 under
the fit is above OUTLIER_CHI2 are left out and the fit is redone as a Gaussian until that set stays.
By default s_trans stays 1 (the stated translation noise) and only s_rot and s_loop are fitted: over
a long chain heading noise, carried through the lever arm, dwarfs the steps' own translation noise,
so the loops hardly constrain s_trans (on KITTI 05 a free s_trans ran to its bound, docs/results.md
section 26). The fit is used only where its model describes the loops (`NoiseScales.misfit`): the
fitted loops' median chi2 within [0.5, 2] x chi2(6)'s median and no scale at its bound (the loops'
may sit at its upper one: their noise is then negligible next to the chain's); else the graph keeps
its stated noise. Pure numpy and scipy; `slam.pose_graph.PoseGraph.calibrate`
takes the chain and the loops from the graph and calls `fit_chain_loops`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from slam import geometry
from slam.odometry.covariance import adjoint

OUTLIER_CHI2 = 22.46  # chi2(6) at 0.999
LOG_SCALE_BOUND = np.log(1e3)  # scales are fitted within 1e-3 .. 1e3
CHI2_MEDIAN_BAND = (0.5 * 5.348, 2.0 * 5.348)  # chi2(6)'s median 5.348: the fit's model must give about that
_ROUNDS = 3  # Gaussian refits after the robust first fit
_T_DOF = 4.0  # the robust first fit's Student t


@dataclass
class NoiseScales:
    """Factors on the stated covariances (variances): odometry edges' rotation block, their
    translation block, and the loops'; `loops` fitted, `outliers` left out of the fit, `chi2_median`
    of the fitted loops under the fitted scales (about 5.3 when the model fits); `applied`: the graph
    was solved with them (`PoseGraph.calibrate`)."""

    rotation: float
    translation: float
    loop: float
    loops: int
    outliers: int
    chi2_median: float
    applied: bool = False

    def misfit(self) -> str | None:
        """Why the fitted model does not describe the loops' residuals, so its scales must not be
        used, or None. A median chi2 far from chi2(6)'s means the residuals are not the model's
        Gaussian (a heavy tail sets the scales, the bulk lies far inside them: KITTI 00 and 05 with
        A-LOAM, docs/results.md section 26); a scale at its bound, that the model cannot explain them,
        but for the loops' at its upper bound: their own noise is then negligible next to the chain's
        (accurate loops on a long chain: KITTI 08 with refined maps, section 27), so the residuals
        are the odometry's, which the fit still measures, and the loops only lose weight."""
        bound = LOG_SCALE_BOUND * (1 - 1e-6)
        at_bound = [name for name, v in (("rotation", self.rotation), ("translation", self.translation),
                                         ("loop", self.loop)) if abs(np.log(v)) >= bound
                    and not (name == "loop" and np.log(v) > 0)]
        if at_bound:
            return f"the {', '.join(at_bound)} scale ran to its bound"
        lo, hi = CHI2_MEDIAN_BAND
        if not lo <= self.chi2_median <= hi:
            return (f"the fitted loops' median chi2 is {self.chi2_median:.2f}, outside [{lo:.2f}, {hi:.2f}]: "
                    "their residuals are not the model's Gaussian")
        return None

    def edge_weights(self) -> np.ndarray:
        """(6,6) D with D I D the scaled information of an edge whose information was I."""
        return np.diag([self.rotation ** -0.5] * 3 + [self.translation ** -0.5] * 3)

    def describe(self) -> str:
        """One line for the run's summary and logs: what was fitted, and whether it was used."""
        how = (f"applied: odometry rotation x{self.rotation:.3g}, translation x{self.translation:.3g}, "
               f"loops x{self.loop:.3g} (variances)" if self.applied
               else f"not applied, the graph keeps its stated noise ({self.misfit() or 'GTSAM could not solve it'})")
        return f"edge noise fitted to {self.loops} loops ({self.outliers} left out): {how}"

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseScales":
        """From `as_dict`'s (a metrics.json "noise_fit")."""
        return cls(**{k: v for k, v in d.items() if k != "misfit"})

    def as_dict(self) -> dict:
        return {"rotation": round(self.rotation, 5), "translation": round(self.translation, 5),
                "loop": round(self.loop, 5), "loops": self.loops, "outliers": self.outliers,
                "chi2_median": round(self.chi2_median, 3), "applied": self.applied, "misfit": self.misfit()}


def _chain_poses(steps: np.ndarray) -> np.ndarray:
    """(K+1,4,4) the chain's nodes in its first frame: node n after steps 0 .. n-1."""
    poses = np.empty((len(steps) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k, step in enumerate(steps):
        poses[k + 1] = poses[k] @ step
    return poses


def chain_covariances(steps: np.ndarray, covariances: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation part, translation part), each (L,6,6): the covariance of T_a_b along a chain of
    steps (K,4,4) (step k from node k to k+1) with body-frame covariances (K,6,6), for each pair
    (a, b) of node indices, a < b (L,2), from the steps' rotation blocks alone and their translation
    blocks alone (their sum is the chain's covariance; cross blocks are dropped). Prefix sums in the
    chain's first frame: cov(T_a_b) = Ad(T_b^-1) (P_b - P_a) Ad(T_b^-1)^T, P_n = sum over k < n of
    Ad(T_k+1) C_k Ad(T_k+1)^T."""
    steps, covariances = np.asarray(steps, float), np.asarray(covariances, float)
    poses = _chain_poses(steps)
    A = adjoint(poses[1:])
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    back = adjoint(geometry.inv(poses[pairs[:, 1]]))
    parts = []
    for block in (slice(0, 3), slice(3, 6)):
        C = np.zeros_like(covariances)
        C[:, block, block] = covariances[:, block, block]
        prefix = np.concatenate([np.zeros((1, 6, 6)), np.cumsum(A @ C @ np.swapaxes(A, 1, 2), axis=0)])
        D = prefix[pairs[:, 1]] - prefix[pairs[:, 0]]
        parts.append(back @ D @ np.swapaxes(back, 1, 2))
    return parts[0], parts[1]


def _chi2(S: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(L,) e_l^T S_l^-1 e_l."""
    return np.einsum("li,li->l", e, np.linalg.solve(S, e[..., None])[..., 0])


def _scales(free_log_scales: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(3,) the scales: the fitted ones (log, clamped) where free, 1 elsewhere."""
    log_scales = np.zeros(3)
    log_scales[free] = np.clip(free_log_scales, -LOG_SCALE_BOUND, LOG_SCALE_BOUND)
    return np.exp(log_scales)


def _nll(free_log_scales: np.ndarray, free: np.ndarray, e: np.ndarray, A: np.ndarray, B: np.ndarray,
         L: np.ndarray, dof: float | None = None) -> float:
    """The loops' negative log likelihood: Gaussian, or with dof a multivariate Student t of that
    many degrees of freedom (heavy tailed, so wrong loops cannot inflate the scales)."""
    sr, st, sl = _scales(free_log_scales, free)
    S = sr * A + st * B + sl * L
    sign, logdet = np.linalg.slogdet(S)
    if np.any(sign <= 0):
        return np.inf
    chi2 = _chi2(S, e)
    if dof is None:
        return float(0.5 * (logdet.sum() + chi2.sum()))
    return float(0.5 * (logdet.sum() + (dof + e.shape[1]) * np.log1p(chi2 / dof).sum()))


def fit_scales(residuals: np.ndarray, rotation_part: np.ndarray, translation_part: np.ndarray,
               loop_covariances: np.ndarray, fit_translation: bool = False) -> NoiseScales:
    """The scales (see the module) from loop residuals (L,6) and their covariance parts (L,6,6)
    each: maximum likelihood over the log scales (Nelder-Mead), first under a Student t (robust to
    wrong loops), then Gaussian on the loops that pass the outlier test, redone until those stay.
    The translation scale stays 1 unless fit_translation."""
    e, A, B, L = (np.asarray(x, float) for x in (residuals, rotation_part, translation_part, loop_covariances))
    free = np.array([True, fit_translation, True])
    use = np.ones(len(e), bool)
    x = np.zeros(int(free.sum()))
    for n in range(_ROUNDS + 1):
        x = minimize(_nll, x, args=(free, e[use], A[use], B[use], L[use], _T_DOF if n == 0 else None),
                     method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 2000}).x
        scales = _scales(x, free)
        chi2 = _chi2(scales[0] * A + scales[1] * B + scales[2] * L, e)
        keep = chi2 < OUTLIER_CHI2
        if keep.sum() < 3 or (n > 0 and np.array_equal(keep, use)):
            break
        use = keep
    return NoiseScales(float(scales[0]), float(scales[1]), float(scales[2]), int(use.sum()),
                       int((~use).sum()), float(np.median(chi2[use])))


def fit_chain_loops(steps: np.ndarray, covariances: np.ndarray, pairs: np.ndarray, loops: np.ndarray,
                    loop_covariances: np.ndarray) -> NoiseScales:
    """The scales from a chain of steps (K,4,4) with body-frame covariances (K,6,6) and loops
    (L,4,4) measuring T_a_b for the node pairs (L,2) (a < b), with covariances (L,6,6)."""
    poses = _chain_poses(steps)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    residuals = []
    for (a, b), T_loop in zip(pairs, loops):
        omega, v = geometry.se3_log(geometry.inv(geometry.inv(poses[a]) @ poses[b]) @ T_loop)
        residuals.append(np.r_[omega, v])
    rotation, translation = chain_covariances(steps, covariances, pairs)
    return fit_scales(np.array(residuals), rotation, translation, loop_covariances)
