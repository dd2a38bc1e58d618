"""slam.bench.oracle_loops' pipeline graph: keyframes as the pipeline picks them, a perfect loop at every
revisit, and the bound it gives for an odometry that drifts."""
from __future__ import annotations

import numpy as np

from slam import geometry
from slam.bench.oracle_loops import pipeline_bound, revisit_loops, select_keyframes
from slam.config import load_config


def two_laps(n_per_lap: int = 400, radius: float = 40.0):
    """Ground truth: two laps of a circle (0.63 m a scan); odometry: the same steps with a yaw bias and noise."""
    rng = np.random.default_rng(1)
    a = np.linspace(0, 4 * np.pi, 2 * n_per_lap, endpoint=False)
    gt = np.stack([geometry.make(R=geometry.rot_z(t + np.pi / 2), t=np.array([radius * np.cos(t), radius * np.sin(t), 0.0]))
                   for t in a])
    odo = [gt[0]]
    for k in range(1, len(gt)):
        step = geometry.inv(gt[k - 1]) @ gt[k]
        odo.append(odo[-1] @ step @ geometry.make(R=geometry.rot_z(2e-4 + rng.normal(0, 2e-4)),
                                                  t=rng.normal(0, 0.005, 3)))
    return gt, np.stack(odo)


def test_keyframes_and_revisits_as_the_pipeline_sees_them() -> None:
    gt, odo = two_laps()
    nodes = select_keyframes(odo, 2.0, 20.0)
    steps = [np.linalg.norm((geometry.inv(odo[a]) @ odo[b])[:3, 3]) for a, b in zip(nodes[:-1], nodes[1:])]
    assert min(steps) >= 2.0 and max(steps) < 2.0 + 0.7  # the first pose at least 2 m on: one scan more at most
    loops = revisit_loops(gt, nodes, 4.0)
    assert loops and all(q - m > 300 for q, m in loops)
    assert all(np.linalg.norm(gt[q][:3, 3] - gt[m][:3, 3]) <= max(steps) for q, m in loops)  # a keyframe a lap earlier
    assert min(q for q, _ in loops) > 300 and len(loops) >= 0.9 * sum(k >= 400 for k in nodes)  # all of lap 2


def test_perfect_loops_remove_most_of_a_drift() -> None:
    gt, odo = two_laps()
    base, bound = pipeline_bound(gt, odo, np.eye(4), load_config())
    assert base > 1.0 and bound < 0.5 * base
