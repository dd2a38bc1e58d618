"""Verify a loop candidate: ICP from each initial guess, keep the best, gate it, weigh it."""
from __future__ import annotations

import inspect
import logging
from collections import OrderedDict
from typing import Any

import numpy as np
from loopclosure.types import LocalMap
from slam.config import VerificationConfig
from slam.geometry import pose_error, transform_points
from verification.acceptance import Acceptance
from verification.initial_guess import CHAIN
from verification.registration import (  # registration_covariance: also this module's interface
    PreparedCloud, Registration, RegistrationOutput, registration_covariance)
from verification.types import VerificationResult

logger = logging.getLogger(__name__)
_SWEEP_ITERATIONS = 4  # times the registration's iterations the sweeps' check may take


class Verifier:
    """ICP + acceptance gates + covariance of the loop for one candidate.

    The values the config sets have no default here (nor in the stages): VerificationConfig holds
    them, and `get_verifier` builds a Verifier from it.
    registration, acceptance: the stages.
    covariance_inflation, covariance_inflation_exponent, covariance_reference_m: the loop's
        covariance is `inflation(C)` times C = `registration_covariance` (the covariance the final
        ICP stage's residuals give if they were independent; they are not: neighbouring points
        share the local maps' errors), plus the floor, where inflation(C) = covariance_inflation
        * (s / covariance_reference_m) ** covariance_inflation_exponent and s = sqrt(trace of C's
        translation block / 3), C's own translation sigma per axis (m). Exponent 0: one inflation
        for every loop. Above 0: a weaker registration (fewer inliers, larger residuals, a less
        constrained scene) is inflated more, as its measured errors grow faster than C does.
    covariance_floor_m, covariance_floor_deg: a sigma per translation (m) and rotation (deg) axis
        added (as variance) to the loop's covariance, for what the residuals cannot show.
    max_correction_m, max_correction_deg: reject when ICP moved farther than this from the guess
        it started from (None: no limit).
    min_information_ratio: reject when the translation block of the registration Hessian (before
        inflation and floor) is this badly conditioned (smallest / largest eigenvalue): ICP cannot
        fix one direction (a corridor, a row of identical cars), so the loop may be off along it
        by a whole repeat (0: off).
    require_converged: reject when small_gicp did not report convergence.
    stop_on_accept: stop trying guesses at the first one that passes every gate.
    view_check_m: after a guess passes every gate, GICP's final stage aligns the keyframes' own
        sweeps (`LocalMap.view`) from its result; where that converges with at least
        view_min_fitness of the query sweep's points as inliers and lands farther than this (m)
        from the maps' pose, the loop is rejected: two measurements of the same relative pose
        disagree by what counts as a wrong loop. A local map merges a window of scans at the
        odometry's poses, so an odometry that slips (along a row of parked cars) stretches it and
        its pose is off by part of the slip; the sweeps hold no odometry. The loop keeps the
        maps' pose (the sweeps' was measured worse where the maps are sound: docs/results.md 22).
        None: no check.
    external_covariance_scale, external: with external (the maps were merged at an external
        odometry's poses, not registered on these scans), the covariance is this times larger: such
        maps carry that odometry's local errors, which the registration cannot see.

    The covariance (`covariance`, and its inverse as the result's `information`) is the one every
    later stage uses: the consistency gate, the group check and the pose graph's loop factor.
    """

    def __init__(
        self,
        registration: Registration,
        acceptance: Acceptance,
        *,
        covariance_inflation: float,
        covariance_inflation_exponent: float,
        covariance_reference_m: float,
        covariance_floor_m: float,
        covariance_floor_deg: float,
        max_correction_m: float | None,
        max_correction_deg: float | None,
        min_information_ratio: float,
        view_check_m: float | None,
        view_min_fitness: float,
        external_covariance_scale: float = 1.0,
        external: bool = False,
        require_converged: bool = True,
        stop_on_accept: bool = True,
        cache_size: int = 16,
    ):
        self.registration = registration
        self.acceptance = acceptance
        self.covariance_inflation = covariance_inflation
        self.covariance_inflation_exponent = covariance_inflation_exponent
        self.covariance_reference_m = covariance_reference_m
        self.floor = np.diag([np.radians(covariance_floor_deg) ** 2] * 3 + [covariance_floor_m ** 2] * 3)
        self.max_correction_m = max_correction_m
        self.max_correction_deg = max_correction_deg
        self.min_information_ratio = min_information_ratio
        self.require_converged = require_converged
        self.stop_on_accept = stop_on_accept
        self.view_check_m, self.view_min_fitness = view_check_m, view_min_fitness
        self.scale = external_covariance_scale if external else 1.0
        # Prepared clouds (downsampled, covariances, KD-tree) by keyframe id: a match keyframe is
        # usually verified against several consecutive queries.
        self._cache: OrderedDict[int, PreparedCloud] = OrderedDict()
        self._view_cache: OrderedDict[int, PreparedCloud] = OrderedDict()  # their sweeps (view_check_m)
        self.cache_size = cache_size

    def _prepare(self, local_map: LocalMap, key: int | None, view: bool = False) -> PreparedCloud:
        """The map's (view: its sweep's) prepared cloud, cached under key (maps and sweeps apart)."""
        cache = self._view_cache if view else self._cache
        if key is not None and key in cache:
            cache.move_to_end(key)
            return cache[key]
        cloud = self.registration.prepare(local_map.view if view else local_map.points)
        if key is not None and self.cache_size > 0:
            cache[key] = cloud
            if len(cache) > self.cache_size:
                cache.popitem(last=False)
        return cloud

    def inflation(self, C: np.ndarray) -> float:
        """The factor a registration covariance C (6,6, rotation first) is inflated by (see the class)."""
        return inflation_factor(C, self.covariance_inflation, self.covariance_inflation_exponent,
                                self.covariance_reference_m)

    def covariance(self, out: RegistrationOutput) -> np.ndarray | None:
        """(6,6) covariance of the loop, rotation (rad) first then translation (m): the inflated
        `registration_covariance` plus the floor, times external_covariance_scale for maps merged at
        an external odometry's poses. None where the registration gives none."""
        C = registration_covariance(out)
        return None if C is None else self.scale * (self.inflation(C) * C + self.floor)

    def information(self, out: RegistrationOutput) -> np.ndarray:
        """(6,6) information, rotation first: the inverse of `covariance` (zeros where there is none)."""
        C = self.covariance(out)
        if C is None:
            return np.zeros((6, 6))
        info = np.linalg.inv(C)
        return 0.5 * (info + info.T)

    def _gate(self, out: RegistrationOutput, T_guess: np.ndarray, metrics) -> tuple[bool, str]:
        ok, reason = self.acceptance.check(metrics)
        if not ok:
            return ok, reason
        if self.require_converged and not out.converged:
            return False, "registration did not converge"
        dt, dr = pose_error(T_guess, out.T)
        if self.max_correction_m is not None and dt > self.max_correction_m:
            return False, f"correction {dt:.2f} m > {self.max_correction_m:g} m"
        if self.max_correction_deg is not None and dr > self.max_correction_deg:
            return False, f"correction {dr:.1f} deg > {self.max_correction_deg:g} deg"
        ratio = translation_conditioning(out.H)
        if ratio < self.min_information_ratio:
            return False, f"degenerate: translation information ratio {ratio:.4f} < {self.min_information_ratio:g}"
        if registration_covariance(out) is None:
            return False, "no covariance: the registration Hessian is not positive definite"
        return True, "accepted"

    def verify(self, query_map: LocalMap, match_map: LocalMap, guesses: list[tuple[str, np.ndarray]],
               keys: tuple[int, int] | None = None, keep_best: int | None = None) -> VerificationResult:
        """Measure T_match_query (query sensor in the match sensor frame) and decide whether to trust it.

        Maps are in their own keyframe sensor frames; guesses are named (4,4) T_match_query
        (see `initial_guess.initial_guesses`). The result is the guess that passed every gate (else
        any), converged, with the highest fitness; metrics use the downsampled clouds.
        keys: (query id, match id) to cache the prepared clouds under (maps must not change).
        keep_best: run ICP only from the guesses that put most of the query near the match map
        (within the first ICP gate), this many of them (a coarse search over many starts).
        """
        src = self._prepare(query_map, None if keys is None else keys[0])
        tgt = self._prepare(match_map, None if keys is None else keys[1])
        tgt_pts = tgt.points
        n_min = self.acceptance.min_points
        if len(src) < n_min or len(tgt) < n_min or not guesses:
            reason = f"too few points ({len(src)}, {len(tgt)} < {n_min})" if guesses else "no initial guess"
            return VerificationResult(False, np.eye(4), np.zeros((6, 6)), 0.0, float("inf"), 0.0, reason)
        if keep_best is not None and len(guesses) > keep_best:
            near = [self.registration.near_fraction(src, tgt, T) for _, T in guesses]
            guesses = [guesses[i] for i in np.argsort(near)[::-1][:keep_best]]
        if tgt.index is None:  # kept with the cached cloud: a match map is verified against several queries
            tgt.index = self.acceptance.index_target(tgt_pts, tgt.normals, tree=tgt.tree)
        target = tgt.index
        src_pts, src_normals = src.points, src.normals
        best = None
        tried = {}

        def attempt(T_guess: np.ndarray, coarse: bool):
            out = self.registration.align_prepared(src, tgt, T_guess, coarse=coarse)
            m = self.acceptance.metrics(transform_points(out.T, src_pts), target, src_normals @ out.T[:3, :3].T)
            return (out, m, *self._gate(out, T_guess, m))

        for name, T_guess in guesses:
            # a guess carried over from an accepted loop that overlaps well tries the final stage
            # alone; the coarse stages only if that fails. Not any guess: in a car park a graph
            # guess a row of cars off overlaps as well, and GICP alone stays in that row.
            fine_first = name == CHAIN and self.registration.fine_ready(src, tgt, T_guess)
            out, m, ok, reason = attempt(T_guess, coarse=not fine_first)
            if fine_first and not ok:
                out, m, ok, reason = attempt(T_guess, coarse=True)
            tried[name] = {"fitness": m.fitness, "rmse": m.rmse, "overlap": m.overlap,
                           "structure_fitness": m.structure_fitness, "reason": reason}
            logger.debug("guess %s: fitness %.2f rmse %.3f overlap %.2f -> %s", name, m.fitness, m.rmse, m.overlap, reason)
            if best is None or (ok, out.converged, m.fitness) > (best[3], best[1].converged, best[2].fitness):
                best = (name, out, m, ok, reason)
            if ok and self.stop_on_accept:
                break
        name, out, m, ok, reason = best
        apart = self._sweeps_apart(query_map, match_map, keys, out.T) if ok else None
        if apart is not None and apart > self.view_check_m:
            ok, reason = False, f"the keyframes' sweeps put it {apart:.2f} m from the maps' pose"
        info = self.information(out) if ok else np.zeros((6, 6))
        return VerificationResult(
            accepted=ok, T_match_query=out.T, information=info, fitness=m.fitness, rmse=m.rmse,
            overlap=m.overlap, reason=reason, initial_guess=name,
            extra={"structure_fitness": m.structure_fitness, "converged": out.converged,
                   "num_inliers": out.num_inliers, "error": out.error, "guesses": tried,
                   "translation_ratio": translation_conditioning(out.H),
                   "registration_covariance": registration_covariance(out),
                   "sweeps_apart_m": apart},
        )

    def _sweeps_apart(self, query_map: LocalMap, match_map: LocalMap, keys: tuple[int, int] | None,
                      T_maps: np.ndarray) -> float | None:
        """How far (m) the keyframes' sweeps, aligned from the maps' T_maps (T_match_query), put the
        query from T_maps; None where the check is off, a map has no sweep, or the sweeps'
        registration does not converge with view_min_fitness inliers (no second opinion)."""
        if self.view_check_m is None or query_map.view is None or match_map.view is None:
            return None
        n_min = self.acceptance.min_points
        if len(query_map.view) < n_min or len(match_map.view) < n_min:
            return None
        src = self._prepare(query_map, None if keys is None else keys[0], view=True)
        tgt = self._prepare(match_map, None if keys is None else keys[1], view=True)
        # until it settles: a sweep pair still sliding after the usual iterations is what the check is for
        out = self.registration.align_prepared(src, tgt, T_maps, coarse=False,
                                               max_iterations=_SWEEP_ITERATIONS * self.registration.max_iterations)
        (apart, turn), fitness = pose_error(T_maps, out.T), out.num_inliers / max(len(src), 1)
        logger.debug("sweeps of %s: converged %s, fitness %.2f, %.2f m / %.2f deg from the maps' pose", keys,
                     out.converged, fitness, apart, turn)
        return apart if out.converged and fitness >= self.view_min_fitness else None


def translation_sigma(C: np.ndarray) -> float:
    """sqrt(trace / 3) of the translation block of a (6,6) covariance (rotation first): its RMS
    sigma per translation axis (m)."""
    return float(np.sqrt(max(np.trace(np.asarray(C, dtype=float)[3:, 3:]) / 3.0, 0.0)))


def inflation_factor(C: np.ndarray, k: float, exponent: float, reference_m: float) -> float:
    """k * (translation_sigma(C) / reference_m) ** exponent: the loop covariance's inflation of a
    registration covariance C (`Verifier.covariance`; slam.bench.nees fits k and the exponent)."""
    if exponent == 0:
        return float(k)
    return float(k * (translation_sigma(C) / reference_m) ** exponent)


def translation_conditioning(H: np.ndarray) -> float:
    """Smallest / largest eigenvalue of the translation block of a (6,6) Hessian (rotation first),
    in [0, 1]; 0 where it is not finite or not positive. Unit-free: the same for any scale of the
    points, the noise or the residual weights."""
    block = np.asarray(H, dtype=float)[3:, 3:]
    if not np.isfinite(block).all():
        return 0.0
    w = np.linalg.eigvalsh(0.5 * (block + block.T))
    return float(max(w[0], 0.0) / w[-1]) if w[-1] > 0 else 0.0


def verifier_params(config: Any = None, /, **params) -> dict[type, dict]:
    """Keyword values of each stage's constructor ({Registration: ..., Acceptance: ..., Verifier:
    ...}): VerificationConfig's defaults, updated from a config section (anything with
    `model_dump()`, e.g. pydantic) and then from flat keyword values. Each name goes to the stage
    whose constructor takes it; unknown names raise ConfigError."""
    values = VerificationConfig().model_dump()
    values.update(config.model_dump() if config is not None else {})
    values.update(params)
    stages = {cls: set(inspect.signature(cls).parameters) - {"registration", "acceptance"}
              for cls in (Registration, Acceptance, Verifier)}
    unknown = sorted(set(values) - set().union(*stages.values()))
    if unknown:
        from slam.errors import ConfigError

        raise ConfigError(f"verification: unknown parameter(s) {', '.join(unknown)}")
    return {cls: {k: v for k, v in values.items() if k in names} for cls, names in stages.items()}


def get_verifier(config: Any = None, /, **params) -> Verifier:
    """A Verifier from a config section and/or flat keyword values, as `verifier_params` (keywords
    win, VerificationConfig's defaults fill in the rest)."""
    kwargs = verifier_params(config, **params)
    return Verifier(Registration(**kwargs[Registration]), Acceptance(**kwargs[Acceptance]), **kwargs[Verifier])
