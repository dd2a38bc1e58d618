"""Initial guesses of T_match_query (pose of the query sensor in the match sensor frame) for ICP."""
from __future__ import annotations

import numpy as np

from slam.geometry import inv, make, rot_z


def graph_guess(T_world_query: np.ndarray, T_world_match: np.ndarray) -> np.ndarray:
    """T_match_query from the current graph estimates of both keyframe sensor poses (4,4)."""
    return inv(np.asarray(T_world_match, dtype=float)) @ np.asarray(T_world_query, dtype=float)


CHAIN = "chain"  # the name of a guess carried over from an accepted loop (see chain_guess)


def chain_guess(T_match_query_loop: np.ndarray, T_world_query_loop: np.ndarray, T_world_match_loop: np.ndarray,
                T_world_query: np.ndarray, T_world_match: np.ndarray) -> np.ndarray:
    """T_match_query of a new pair next to an accepted loop: the loop's ICP pose carried over
    with the graph's relative poses on each side, inv(T_wm) T_wm' T_m'q' inv(T_wq') T_wq.

    Both relative poses span a few keyframes of one trajectory, so drift cancels in them: the
    guess is as good as the loop, whatever the graph's global error."""
    return inv(T_world_match) @ T_world_match_loop @ T_match_query_loop @ inv(T_world_query_loop) @ T_world_query


def initial_guesses(
    T_graph: np.ndarray | None = None,
    yaw: float | None = None,
    chained: np.ndarray | None = None,
    use_graph: bool = True,
    use_descriptor: bool = True,
    same_yaw_deg: float = 10.0,
    same_place_m: float = 2.0,
) -> list[tuple[str, np.ndarray]]:
    """Named (4,4) guesses of T_match_query to try in order.

    T_graph: T_match_query from the graph, inv(T_world_match) @ T_world_query (see `graph_guess`).
    yaw: heading of the query sensor in the match sensor frame from the descriptor, radians.
    chained: T_match_query from `chain_guess` (or T_graph itself where the two agree), tried
        first as "chain" when given.
    Returns up to three guesses (four with "chain"):
      "graph": T_graph (good while drift is small);
      "graph+yaw": the graph translation with the descriptor yaw (drifted heading, close position);
      "descriptor": rot_z(yaw), zero translation (drifted far; a reverse-direction revisit).
    "graph+yaw" is skipped when the descriptor yaw is within `same_yaw_deg` of the graph's (it
    would repeat "graph"), and "descriptor" too when the graph also puts the two within
    `same_place_m` (it would start ICP where "graph" did). Falls back to [("identity", I)] when
    nothing is given.
    """
    guesses: list[tuple[str, np.ndarray]] = [] if chained is None else [(CHAIN, np.asarray(chained, dtype=float))]
    graph = None
    if use_graph and T_graph is not None:
        graph = np.asarray(T_graph, dtype=float)
        if chained is None or not np.array_equal(chained, graph):  # else "chain" starts there already
            guesses.append(("graph", graph))
    if use_descriptor and yaw is not None and np.isfinite(yaw):
        same_yaw = same_place = False
        if graph is not None:
            dyaw = np.angle(np.exp(1j * (yaw - np.arctan2(graph[1, 0], graph[0, 0]))))
            same_yaw = abs(np.degrees(dyaw)) <= same_yaw_deg
            same_place = float(np.linalg.norm(graph[:3, 3])) < same_place_m
            if not same_yaw:
                guesses.append(("graph+yaw", make(rot_z(yaw), graph[:3, 3])))
        if not (same_yaw and same_place):
            guesses.append(("descriptor", make(rot_z(yaw))))
    return guesses or [("identity", np.eye(4))]
