"""Typed configuration: pydantic sections under one root, loaded from YAML, unknown keys rejected."""
from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from scipy.spatial.transform import Rotation

from slam import geometry
from slam.errors import ConfigError


class Section(BaseModel):
    """Base of every section: a typo anywhere in the YAML is an error, never silently dropped."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DataConfig(Section):
    max_range: float = Field(100.0, gt=0, description="points farther than this (m) are ignored")
    min_range: float = Field(2.0, ge=0, description="points nearer than this (m) are ignored (the car itself)")
    deskew: bool = Field(True, description="motion-compensate scans to mid-sweep when per-point times exist")
    azimuth_timestamps: Literal["auto", "always", "never"] = Field(
        "auto", description="derive per-point times from azimuth when the format has none (spinning "
                            "LiDAR, sweep cut behind the sensor) and deskew with them; auto: when the first "
                            "scans fit each other clearly better so (a check on turning pairs at the start of "
                            "a run, slam.odometry.deskew.check_sweep_distortion). Scans with per-point times "
                            "of their own are deskewed from those, whatever this says")
    scan_rate_hz: float = Field(10.0, gt=0, description="assumed rate when the dataset has no timestamps")


class ExternalOdometryConfig(Section):
    """Poses from the user's own odometry (`--odometry FILE`, a bag topic, or the library back-end)."""

    match: Literal["auto", "index", "timestamp"] = Field(
        "auto", description="pair poses with scans by index, by timestamp (SE(3) interpolation), or auto: "
                            "by timestamp when the file has stamps overlapping the scans', else by index")
    max_gap_s: float = Field(0.5, gt=0, description="a scan between two odometry samples farther apart than this has no pose")
    max_speed_mps: float = Field(40.0, gt=0, description="a step faster than this is a jump: reported, and its "
                                 "graph edge down-weighted")
    max_rot_deg_per_s: float = Field(180.0, gt=0, description="... or one turning faster than this")
    jump_sigma_scale: float = Field(100.0, ge=1, description="sigmas of a keyframe edge across a jump are multiplied by this")
    sigma_m: float = Field(0.3, gt=0, description="odometry uncertainty per step given to the DOM when no "
                           "covariance comes with the poses (m; KISS-ICP's threshold plays this part otherwise)")
    use_covariance: bool = Field(True, description="keyframe edges from the per-step covariances, compounded "
                                 "along the edge, when the odometry provides them, else the drift model below")
    drift_rot_deg_per_sqrt_m: float | None = Field(
        None, gt=0, description="drift model of an external odometry whose poses carry no covariance (off by "
        "default): a random walk, each keyframe edge's rotation sigma (deg, per axis) is this times sqrt(metres "
        "travelled, at least drift_min_distance_m). 0.01 (with drift_trans_m_per_sqrt_m 0.1) fits A-LOAM: fitted with "
        "perfect loops (slam.bench.oracle_loops) on KITTI 06, 07 and 09, checked on 00, 05 and 08 (docs/results.md "
        "section 7); it is too stiff for an odometry that drifts more (a 0.03 deg/m heading bias then closes no "
        "loop). null, or null drift_trans_m_per_sqrt_m: such edges take the fixed pose_graph.odom_* model")
    drift_trans_m_per_sqrt_m: float | None = Field(
        None, gt=0, description="drift model: translation sigma (m, per axis) of a keyframe edge per sqrt(metre) "
        "(A-LOAM: 0.1)")
    drift_min_distance_m: float = Field(0.5, gt=0, description="drift model: an edge shorter than this (a turn on "
                                        "the spot, a stop) is given the sigmas of this distance")
    refine_maps: bool = Field(True, description="merge the local maps at poses registered on the scans "
                              "(VGICP frame-to-map, as odometry.kind vgicp, from the external odometry's step), not at "
                              "the external poses: an odometry's local errors (a heading slip) bend maps merged at its "
                              "poses, and so the loops measured on them; the graph's edges keep the external "
                              "odometry. One VGICP registration per scan (docs/results.md section 27). For an odometry "
                              "locally more accurate than VGICP on these scans (ground truth, a tightly coupled LIO) "
                              "with sparse scans (32 beams or fewer) the registration slides the maps along the street "
                              "(up to 0.5 m on a 32-beam town, section 27): set refine_weak_ratio (3) there, or turn "
                              "this off")
    refine_max_correction_m: float = Field(1.0, gt=0, description="refine_maps: a scan the registration moves "
                                           "farther than this from the external step stays at the external step")
    refine_max_correction_deg: float = Field(2.0, gt=0, description="... or turns more than this (deg)")
    refine_weak_ratio: float | None = Field(None, gt=1, description="refine_maps: take the registration's "
                                            "translation only along the directions it constrains well (sigma under "
                                            "this times the best-constrained direction's), the external step along "
                                            "the others (a street a sparse scan barely fixes; rotation is always the "
                                            "registration's); None: every direction. Keeps a locally exact odometry's "
                                            "maps from sliding on sparse scans; on dense ones it leaves an odometry's "
                                            "errors along their weaker directions in the maps (docs/results.md section 28, "
                                            "where 3 was measured)")
    extrinsic: list[float] | None = Field(
        None, description="bag odometry: T_base_lidar, the LiDAR's pose in the frame the odometry poses "
        "(its child frame, e.g. base_link), as x y z roll pitch yaw (m, rad; R = Rz(yaw) Ry(pitch) Rx(roll), "
        "as tf) or 16 numbers (a row-major 4x4). Default: the bag's /tf_static chain from that frame to the "
        "clouds' frame_id; the identity when they are the same frame")

    @field_validator("extrinsic")
    @classmethod
    def _rigid_extrinsic(cls, v: list[float] | None) -> list[float] | None:
        if v is not None:
            problem = "needs 6 (x y z roll pitch yaw) or 16 (4x4) numbers" if len(v) not in (6, 16) else \
                geometry.rigid_problem(_matrix(v))
            if problem:
                raise ValueError(f"extrinsic {problem}")
        return v

    def T_base_lidar(self) -> np.ndarray | None:
        """`extrinsic` as a (4,4) T_base_lidar, or None when not given."""
        return None if self.extrinsic is None else geometry.orthonormalize(_matrix(self.extrinsic))


def _matrix(values: list[float]) -> np.ndarray:
    """(4,4) of x y z roll pitch yaw (ROS/tf: R = Rz(yaw) Ry(pitch) Rx(roll)) or of 16 row-major numbers."""
    v = np.asarray(values, dtype=float)
    if v.size == 16:
        return v.reshape(4, 4)
    return geometry.make(Rotation.from_euler("xyz", v[3:]).as_matrix(), v[:3])


class OdometryConfig(Section):
    kind: Literal["vgicp", "kiss-icp"] = Field(
        "vgicp", description="vgicp: KISS-ICP's pipeline (deskew, constant-velocity prediction, adaptive threshold) "
        "with small_gicp's VGICP registration on a Gaussian voxel map (one voxel per point, not a 27-voxel search); "
        "kiss-icp: KISS-ICP as published")
    voxel_size: float | None = Field(None, description="map voxel (m), also vgicp's source downsampling; "
                                     "default max_range/100")
    max_points_per_voxel: int = Field(20, description="kiss-icp: points kept per map voxel")
    initial_threshold: float = Field(2.0, description="adaptive threshold (both kinds): its value before any motion (m)")
    min_motion_th: float = Field(0.1, description="... steps shorter than this (m) do not update it")
    max_num_iterations: int = Field(500, description="kiss-icp: ICP iterations at most")
    convergence_criterion: float = Field(1e-4, description="kiss-icp: ICP stops below this update")
    max_num_threads: int = Field(0, description="registration threads (0: all cores for kiss-icp, 1 for vgicp)")
    kiss_icp_drift_rot_deg_per_sqrt_m: float | None = Field(
        None, gt=0, description="kiss-icp: a drift model for its keyframe edges (KISS-ICP gives no Hessian; off by "
        "default, the fixed pose_graph.odom_* model then): a random walk, rotation sigma (deg, per axis) = this times "
        "sqrt(metres travelled, at least 0.5). docs/results.md section 28 has KISS-ICP's typical rates: honest edges on "
        "towns, but KISS-ICP's slips of a few degrees in dense vegetation are far outside them and the gate then "
        "takes no loop at all")
    kiss_icp_drift_trans_m_per_sqrt_m: float | None = Field(
        None, gt=0, description="kiss-icp: ... translation sigma (m, per axis) per sqrt(metre)")
    num_neighbors: int = Field(10, ge=3, description="vgicp: neighbours for each source point's covariance")
    vgicp_max_iterations: int = Field(20, ge=1, description="vgicp: Gauss-Newton iterations at most")
    map_horizon: int = Field(100, ge=1, description="vgicp: map voxels unseen for this many scans are dropped")
    background: bool = Field(True, description="`pse-slam run` / `bench`: the odometry in its own process, beside the "
                             "back-end (same poses; the two share the cores instead of taking turns)")
    max_ahead: int = Field(8, ge=1, description="... at most this many scans ahead of the back-end")
    external: ExternalOdometryConfig = ExternalOdometryConfig()

    @model_validator(mode="after")
    def _kiss_icp_drift_both_or_neither(self) -> "OdometryConfig":
        if (self.kiss_icp_drift_rot_deg_per_sqrt_m is None) != (self.kiss_icp_drift_trans_m_per_sqrt_m is None):
            raise ValueError("kiss_icp_drift_rot_deg_per_sqrt_m and kiss_icp_drift_trans_m_per_sqrt_m go together: "
                             "set both (the drift model) or neither (the fixed pose_graph.odom_* model)")
        return self


class KeyframeConfig(Section):
    distance_m: float = Field(2.0, gt=0, description="new keyframe after travelling this far")
    angle_deg: float = Field(20.0, gt=0, description="... or after turning this much")


class DomConfig(Section):
    """The dynamic occupancy map (slam/local_maps/dom.py has the model)."""

    leaf_size: float = Field(0.3, gt=0, description="leaf edge (m)")
    extent_m: float = Field(70.0, gt=0, description="leaves farther than this horizontally from the robot are dropped (m)")
    height_min_m: float = Field(-6.0, lt=0, description="... or lower than this below the sensor (m)")
    height_max_m: float = Field(13.0, gt=0, description="... or higher than this above it (m)")
    log_odds_hit: float = Field(0.85, gt=0, description="log-odds added to a leaf holding a return (OctoMap: p 0.7)")
    log_odds_miss: float = Field(-0.4, lt=0, description="log-odds added to a leaf a ray passed through (p 0.4)")
    clamp_min: float = Field(-2.0, lt=0, description="log-odds clamp (OctoMap: p 0.12)")
    clamp_max: float = Field(3.5, gt=0, description="log-odds clamp (OctoMap: p 0.97)")
    occupancy_threshold: float = Field(0.5, ge=0.5, lt=1, description="exported leaves have a probability above this (OctoMap: 0.5)")
    prune_log_odds: float = Field(0.05, ge=0, description="leaves whose |log-odds| decayed below this are dropped")
    max_retain: float = Field(0.98, gt=0, le=1, description="motion update: log-odds factor at zero odometry uncertainty")
    sigma_ref_m: float = Field(1.0, gt=0, description="... squared when the odometry uncertainty (KISS-ICP's adaptive "
                               "threshold, m) reaches this: retain = max_retain ** (1 + (sigma/sigma_ref)^2)")
    free_margin_m: float = Field(0.5, ge=0, description="a leaf is free when nearer than its pixel's return by this ...")
    free_margin_fraction: float = Field(0.1, ge=0, lt=1, description="... plus this fraction of the return's range "
                                        "(grazing beams over the ground land metres beyond the leaf they pass)")
    image_rows: int = Field(64, ge=1, description="free-space range image: elevation pixels over the scan's span")
    image_cols: int = Field(512, ge=8, description="... and azimuth pixels over 360 degrees")
    max_points: int | None = Field(30000, ge=1, description="rays used per scan: a strided subset (None: all)")


class LocalMapConfig(Section):
    kind: Literal["dom", "accumulate", "scan"] = "accumulate"
    window_m: float = Field(20.0, ge=0, description="scans within +-window/2 of travel around the keyframe")
    max_scans: int = Field(60, ge=1, description="scan buffer; a keyframe's map is built when it is full at the latest")
    voxel_size: float = Field(0.3, gt=0, description="voxel downsampling of the local map (m)")
    max_range: float = Field(60.0, gt=0, description="crop radius around the keyframe (m)")
    dom: DomConfig = DomConfig()


class ScanContextConfig(Section):
    num_rings: int = 20
    num_sectors: int = 60
    max_range: float = 80.0
    lidar_height: float = 1.73


class M2dpConfig(Section):
    num_azimuths: int = Field(4, ge=1, description="projection plane azimuths (p)")
    num_elevations: int = Field(16, ge=1, description="projection plane elevations (q)")
    num_rings: int = Field(8, ge=1, description="polar grid rings per plane (l)")
    num_sectors: int = Field(16, ge=1, description="polar grid sectors per plane (t)")
    min_points: int = Field(100, ge=3, description="maps with fewer points get an empty description")


class FastHistogramConfig(Section):
    num_bins: int = Field(80, ge=1, description="range histogram bins")
    max_range: float = Field(60.0, gt=0, description="histogram upper edge (m); farther points are dropped")
    min_points: int = Field(100, ge=1, description="maps with fewer points in range get an empty description")


class PseMatchConfig(Section):
    weights: str = Field("default", description="weights file, or 'default' for the ones shipped in the package")
    segmenter: Literal["geometric", "learned", "labels"] = Field(
        "geometric", description="point attributes: geometric (sees points only), learned (a range-image network, "
        "points only), or labels: the dataset's SemanticKITTI labels, an oracle that real scans do not have "
        "(metrics.json, the report and the summary say so when it is used)")
    threads: int | None = Field(1, ge=1, description="torch CPU threads for inference")
    min_points: int = Field(100, ge=1, description="maps with fewer static points get an empty description")
    # the geometric segmenter's sensor (loopclosure/semantics/sensor.py)
    sensor_height_m: float | None = Field(None, gt=0, description="LiDAR height above the ground (m); None: "
                                          "estimated from the clouds (the dominant low plane below the sensor)")
    vertical_fov_deg: tuple[float, float] | None = Field(
        None, description="(lowest, highest) beam elevation (deg), e.g. [-24.8, 2] HDL-64E, [-30, 10] HDL-32E, "
                          "[-22.5, 22.5] OS1-64, [-35, 35] Livox Avia; None: estimated (elevation percentiles)")
    level_tilt_deg: float | None = Field(5.0, ge=0, description="clouds whose ground plane is tilted more than "
                                         "this (handheld sensors) are levelled before segmentation; None: never")
    wall_normal_z: float | None = Field(None, gt=0, le=1, description="geometric segmenter: a structure patch "
                                        "(1 m column x 0.5 m height) whose normal has a larger |z| is not a wall but "
                                        "an object (hedges, tree lines); e.g. 0.3 on real scans; None: off")
    porous_share: float | None = Field(0.01, ge=0, le=1, description="geometric segmenter: a 2 m column of structure "
                                       "where more than this share of the keyframe scan's beams beside its points went "
                                       "on past them is not a wall but an object (vegetation, fences); None: off")
    ground_roughness: float | None = Field(0.06, gt=0, description="geometric segmenter: in a 0.5 m column "
                                           "whose ground-band points' heights spread more than this (m, standard "
                                           "deviation) they are low vegetation, not ground; None: off")


class PseMatchScConfig(Section):
    sc_weight: float = Field(0.9, ge=0, le=1, description="pse-match-sc: Scan Context's share of the re-ranking "
                             "distance (each part divided by its descriptor's own threshold); the two descriptors "
                             "take their pse_match and scan_context sections")
    key: Literal["scan-context", "joint"] = Field(
        "scan-context", description="pse-match-sc: the key retrieval searches before re-ranking: scan-context = Scan "
                                    "Context's ring key; joint = PSE-Match's key and the ring key, each unit length")
    bev_weight: float = Field(0.5, ge=0, description="pse-match-sc: weight of the bird's-eye-view check in the score "
                              "of a ranked candidate (retrieval.csv, loops.csv: its distance + this * (1 - agreement); "
                              "loopclosure/bev.py: the grids of the two maps' points above the ground, correlated at "
                              "the best shift, the query turned by the yaw estimate); it neither re-ranks nor decides "
                              "what is verified (max_descriptor_distance, on the distance); 0: off")
    sc_shifts_m: tuple[float, ...] = Field(
        (3.0, 6.0, 9.0), description="pse-match-sc: Scan Context's part also compares the query with each "
                                     "candidate seen from virtual origins this far (m) ahead of and behind it along "
                                     "its heading, and keeps the best (a place passed a few metres further along the "
                                     "road); empty: off")
    sc_lateral_m: tuple[float, ...] = Field(
        (3.0,), description="pse-match-sc: ... and from virtual origins this far (m) to either side of its "
                            "heading (a revisit in the other direction drives the other lane); empty: off")
    sc_shift_cost: float = Field(0.02, ge=0, description="pse-match-sc: ... each virtual origin's Scan Context "
                                 "distance is raised by this per metre of its shift, so a keyframe seen from its own "
                                 "origin wins where one is near (a SLAM run's dense keyframes) and a shifted one only "
                                 "where none is")


class LoopClosureConfig(Section):
    enabled: bool = True
    descriptor: str = Field("pse-match-sc", description="loop descriptor: pse-match-sc (PSE-Match and Scan Context "
                            "together: Scan Context's candidates re-ranked by both), pse-match, scan-context, m2dp, fast-histogram")
    scan_context: ScanContextConfig = ScanContextConfig()
    m2dp: M2dpConfig = M2dpConfig()
    fast_histogram: FastHistogramConfig = FastHistogramConfig()
    pse_match: PseMatchConfig = PseMatchConfig()
    pse_match_sc: PseMatchScConfig = PseMatchScConfig()
    num_candidates: int = Field(10, ge=1, description="nearest keys re-ranked by the full distance")
    max_verifications: int = Field(2, ge=1, description="best candidates per query sent to ICP")
    max_accepted: int | None = Field(1, ge=1, description="... stopping after this many are accepted (None: all of "
                                     "them): one loop per query is enough for the graph, and the second candidate's "
                                     "map would be prepared for ICP for nothing")
    max_descriptor_distance: float | None = Field(
        None, gt=0, description="candidates farther are not verified; default: the descriptor's own "
                                "(scan-context 0.5, pse-match 0.8, pse-match-sc 1.0)")
    max_drift_m: float = Field(10.0, ge=0, description="candidates farther apart in the graph than this ...")
    max_drift_fraction: float = Field(0.1, ge=0, description="... plus this fraction of the path driven between "
                                      "them are not verified: no odometry drifts that far")
    exclusion_seconds: float = Field(30.0, ge=0, description="only entries older than this are searched")
    exclusion_keyframes: int = Field(50, ge=0, description="... and not within this many recent keyframes")
    chain_keyframes: int = Field(3, ge=0, description="a query at most this many keyframes after an accepted loop in "
                                 "the graph, against a match at most this many from that loop's, starts ICP from the "
                                 "loop's pose carried over with the odometry (verification.fine_first_fraction); 0: off")
    chain_agree_m: float = Field(0.5, ge=0, description="... the graph's own guess instead when it is this near "
                                 "the carried-over pose (m) ...")
    chain_agree_deg: float = Field(2.0, ge=0, description="... and this near (deg)")
    min_loop_spacing_m: float = Field(4.0, ge=0, description="a keyframe less than this far (odometry travel) after "
                                      "the query of the latest loop in the graph is described and indexed, not "
                                      "verified (hdl_graph_slam's accum_distance_thresh): a revisit gets a loop every "
                                      "this many metres instead of every keyframe (2 m), for half the ICP; 0: verify "
                                      "every keyframe")
    min_loop_spacing_turn_deg: float = Field(15.0, gt=0, description="... except a candidate whose heading relative "
                                             "to its match differs this much (deg) from that loop's: through a "
                                             "junction the earlier drive crossed, or on a curve into a street driven "
                                             "before, it sees the place from another side")


class VerificationConfig(Section):
    voxel_size: float = Field(0.5, gt=0, description="ICP input downsampling (m)")
    max_correspondence_distance: float = Field(1.0, gt=0, description="final GICP correspondence gate (m)")
    coarse_correspondence_distances: tuple[float, ...] = Field(
        (5.0, 2.5), description="point-to-plane stages before GICP, to pull in drifted guesses (m)")
    coarse_voxel_size: float | None = Field(1.0, gt=0, description="the point-to-plane stages run on maps "
                                            "downsampled to this (m; None: on the GICP input)")
    coarse_min_inlier_fraction: float = Field(0.2, ge=0, le=1, description="skip a guess from which fewer query "
                                              "points than this lie within the first ICP gate of the match map (no overlap)")
    fine_first_fraction: float = Field(0.5, ge=0, le=1, description="a guess carried over from an accepted loop "
                                       "(loop_closure.chain_keyframes) that puts this fraction of the query within the "
                                       "final gate of the match map tries GICP alone first, the point-to-plane stages "
                                       "only if that fails (0: always all stages)")
    registration_type: Literal["GICP", "VGICP", "PLANE_ICP", "ICP"] = "GICP"
    coarse_registration_type: Literal["GICP", "VGICP", "PLANE_ICP", "ICP"] = "PLANE_ICP"
    num_threads: int = Field(2, ge=1, description="small_gicp threads: the odometry worker leaves time on the "
                             "other core, and a revisit's ICP is what holds the back-end up")
    inlier_distance: float = Field(0.5, gt=0, description="a point within this (m) of the other map is an inlier")
    min_fitness: float = Field(0.5, ge=0, le=1, description="accept only above this inlier fraction")
    max_rmse: float = Field(0.35, gt=0, description="accept only below this inlier RMSE (m)")
    min_overlap: float = Field(0.3, ge=0, le=1, description="accept only above this voxel overlap")
    overlap_voxel: float = Field(1.0, gt=0, description="voxel size of the overlap test (m)")
    structure_max_normal_z: float = Field(0.7, gt=0, le=1, description="points with |normal z| below are structure")
    min_structure_fitness: float = Field(0.4, ge=0, le=1, description="fitness of walls/poles alone; ground aligns anywhere")
    min_points: int = Field(100, ge=1, description="maps with fewer points are rejected")
    covariance_inflation: float = Field(1222.0, gt=0, description="the loop's covariance is this times the "
                                        "covariance its ICP residuals give (residual variance per inlier times the "
                                        "inverse GICP Hessian, metres and radians), as residuals of neighbouring "
                                        "points are correlated, times (s / covariance_reference_m) ** "
                                        "covariance_inflation_exponent with s that covariance's translation sigma per "
                                        "axis; fitted so that loop errors match it (slam.bench.nees)")
    covariance_inflation_exponent: float = Field(1.03, ge=0, description="how fast the inflation grows with the "
                                                 "registration covariance's own translation sigma (a weaker "
                                                 "registration's errors grow faster than its residuals show); 0: one "
                                                 "inflation for all. 1.03 with covariance_inflation 1222: fitted on a "
                                                 "town, a car park and a corridor world together (docs/results.md "
                                                 "section 23); 2.86 with 2150 on towns alone (13.1) is too loose on "
                                                 "the car park and the corridor")
    covariance_reference_m: float = Field(0.001, gt=0, description="the registration translation sigma (m) at "
                                          "which the inflation is covariance_inflation")
    covariance_floor_m: float = Field(0.005, ge=0, description="translation sigma (m) added per axis to the loop's "
                                      "covariance, for errors the ICP residuals cannot show")
    covariance_floor_deg: float = Field(0.01, ge=0, description="rotation sigma (deg) added likewise")
    min_information_ratio: float = Field(0.003, ge=0, le=1, description="reject if the translation block of the "
                                         "GICP Hessian is this ill-conditioned (smallest / largest eigenvalue, before "
                                         "inflation and floor): ICP cannot fix one direction (corridor, a row of "
                                         "identical cars)")
    max_correction_m: float | None = Field(None, description="reject if ICP moved this far from its guess")
    max_correction_deg: float | None = None
    view_check_m: float | None = Field(1.0, gt=0, description="after the maps' ICP passes every gate, align the "
                                       "two keyframes' own sweeps from its result (GICP, final gate); where that "
                                       "converges with view_min_fitness, reject the loop if it lands farther than "
                                       "this (m) from the maps' pose (local maps stretch where the odometry slips, "
                                       "the sweeps do not; the loop keeps the maps' pose). None: no check")
    view_min_fitness: float = Field(0.5, ge=0, le=1, description="share of the query sweep's points that must be "
                                    "inliers for the sweeps' check to count")
    external_covariance_scale: float = Field(3.0, gt=0, description="with an external odometry (--odometry, a bag's "
                                             "odometry topic, the Python back-end) and odometry.external.refine_maps "
                                             "off, the loop covariance is this times larger: the keyframe maps are then "
                                             "merged at that odometry's poses and carry its local errors, which the "
                                             "registration cannot see (fitted with A-LOAM: docs/results.md 24); not "
                                             "applied to refined maps, whose loops are as honest as our own odometry's "
                                             "(section 27); 1: as for our own odometry")


class PoseGraphConfig(Section):
    odometry_covariance: Literal["registration", "model"] = Field(
        "registration", description="noise of the keyframe edges of our odometry (odometry.kind). registration: each "
        "scan's step covariance from its VGICP registration (residual variance times the inverse Hessian, as a "
        "loop's), times odometry_covariance_inflation, compounded along the edge with the adjoint; kiss-icp gives "
        "no Hessian and takes the fixed model (odom_*), or its drift model when set (odometry.kiss_icp_drift_*). model: "
        "the fixed model on every edge. External odometry "
        "uses its own covariances either way (odometry.external.use_covariance)")
    odometry_covariance_inflation: float = Field(
        17.0, gt=0, description="registration: the step covariance is this times the one the residuals give (they "
        "are correlated, and the map the scan is registered to has errors of its own); fitted so that the "
        "odometry edges' NEES is 6 on towns 1 and 3 (slam.bench.nees)")
    odom_trans_sigma_m: float = Field(0.05, gt=0, description="fixed model: odometry translation sigma per keyframe "
                                      "edge (floor; a guess, not fitted). Every edge's with odometry_covariance "
                                      "model, and the fallback where the odometry gives no covariance (a failed "
                                      "registration, a skipped scan; kiss-icp when odometry.kiss_icp_drift_* is null, "
                                      "external poses without covariances when odometry.external.drift_* is null)")
    odom_trans_sigma_per_m: float = Field(0.02, ge=0, description="fixed model: ... plus this much per metre travelled")
    odom_rot_sigma_deg: float = Field(0.05, gt=0, description="fixed model: odometry rotation sigma per edge (floor)")
    odom_rot_sigma_deg_per_m: float = Field(0.02, ge=0, description="fixed model: ... plus this much per metre travelled")
    robust_kernel: Literal["cauchy", "huber", "tukey", "geman-mcclure"] = "cauchy"
    kernel_width: float = Field(3.0, gt=0, description="robust kernel width in whitened (sigma) units")
    extra_iterations: int = Field(10, ge=0, description="iSAM2 relinearizations, at most, after a loop that turned "
                                  "the graph (PoseGraph.RELINEARIZE_NOW_RAD) and before the poses are read out")
    loop_every_keyframes: int = Field(20, ge=1, description="loops wait and enter iSAM2 together once per this many "
                                      "keyframes (their update, the expensive one, then comes that rarely; the gate and "
                                      "the group check see them at once, the graph's estimate when they enter); 1: each "
                                      "loop at once")
    fit_noise: Literal["off", "external", "all"] = Field(
        "external", description="at the end of the run, scale the odometry edges' rotation covariances and "
        "the loops' by the maximum-likelihood fit to the accepted loops' residuals against the "
        "odometry chain (slam.noise_fit), and solve the graph again with them (the scales go to metrics.json, "
        "the scaled edges to odometry_edges.csv): the stated edge noise is a guess the loops measure. external: "
        "only when the poses come from an external odometry (--odometry, a bag's odometry topic, the Python "
        "back-end); all: our odometry's runs too; off: never")
    fit_noise_min_loops: int = Field(10, ge=3, description="fit_noise needs at least this many accepted loops "
                                     "along the odometry chain, else the graph keeps its stated noise")


class ConsistencyConfig(Section):
    """Checks a verified loop must pass before it shapes the map (on top of the robust kernel)."""

    enabled: bool = Field(True, description="Mahalanobis gate: the loop must agree with the graph within "
                          "the graph's uncertainty (joint marginal of the two keyframes)")
    probability: float = Field(0.999, gt=0, lt=1, description="chi-square bound of the gate and of GNC's inliers")
    group_check: Literal["gnc", "none"] = Field("gnc", description="loops must agree with each other: GTSAM's "
                                                 "graduated non-convexity (TLS) over every verified loop")
    readmit_factor: float = Field(4.0, ge=1, description="the group check may let in a loop the gate held back "
                                  "only if its chi-square was under this times the gate's bound (an aliased "
                                  "cluster far from the graph stays out)")
    group_every_keyframes: int = Field(10, ge=1, description="run the group check at most this often (it is "
                                       "batch), and at the end of the run")
    group_window_keyframes: int | None = Field(25, ge=1, description="during a run the group check takes the loops "
                                               "offered since the last one and the loops among the keyframes within "
                                               "this many odometry edges of theirs, on that part of the graph; at the "
                                               "end of the run every loop (None: every loop each time)")
    inject_outliers: float = Field(0.0, ge=0, lt=1, description="testing: this fraction of the loops offered to "
                                   "the graph are random wrong ones (marked injected in loops.csv)")
    inject_kind: Literal["random", "slide"] = Field("random", description="random: to any older keyframe, "
                                                    "claiming a pose within inject_max_m at any yaw; slide: to an older keyframe "
                                                    "near in the graph, claiming its graph pose slid 1-inject_max_m along the "
                                                    "heading (a repeated facade)")
    inject_max_m: float = Field(10.0, gt=0, description="injected loops' claimed offset bound (m)")
    inject_seed: int = 0


class SessionConfig(Section):
    """Runs against a saved session (multi-session mapping)."""

    alignment_loops: int = Field(2, ge=1, description="accepted loops into the saved map that must agree before "
                                 "the new run is placed in the map's frame")
    alignment_tolerance_m: float = Field(2.0, gt=0, description="... agreeing within this translation (m)")
    alignment_tolerance_deg: float = Field(5.0, gt=0, description="... and this rotation (deg)")
    map_voxel_size: float = Field(0.5, gt=0, description="saved local maps are downsampled to this (m)")


class RelocalizationConfig(Section):
    num_candidates: int = Field(10, ge=1, description="keyframes of the saved map verified per query scan")
    yaw_steps: int = Field(8, ge=1, description="starts per candidate: the descriptor yaw, plus turns of 360/this")
    icp_starts: int = Field(2, ge=1, description="... of which ICP runs from those putting most of the scan near "
                                                 "the keyframe's map")


class OutputConfig(Section):
    flush_every_keyframes: int = Field(50, ge=1, description="rewrite pose files this often during a run")
    report: bool = Field(True, description="plots (plot_*.png) and report.html in the results folder at the end")


class ViewerConfig(Section):
    """The rerun view of a run (`--viewer`, `--save-rrd`); nothing is logged without one of them."""

    scan_every: int = Field(1, ge=1, description="log every n-th scan")
    max_scan_points: int = Field(30000, ge=100, description="a logged scan is thinned to at most this many points")
    max_map_points: int = Field(100000, ge=100, description="... and a keyframe's local map to this many")
    projection_grid: int = Field(60, ge=8, description="spherical projection image, cells per side (pse-match: its own)")
    projection_max_range_m: float = Field(50.0, gt=0, description="... its range for proximity 0 (m)")
    projection_zoom: float = Field(2.0, ge=1, description="... its elevation stretch (loopclosure/projection.py)")


class SlamConfig(Section):
    data: DataConfig = DataConfig()
    odometry: OdometryConfig = OdometryConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    local_map: LocalMapConfig = LocalMapConfig()
    loop_closure: LoopClosureConfig = LoopClosureConfig()
    verification: VerificationConfig = VerificationConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    consistency: ConsistencyConfig = ConsistencyConfig()
    session: SessionConfig = SessionConfig()
    relocalization: RelocalizationConfig = RelocalizationConfig()
    output: OutputConfig = OutputConfig()
    viewer: ViewerConfig = ViewerConfig()


def load_config(path: Path | None = None, **overrides: dict) -> SlamConfig:
    """Defaults, updated from a YAML file, then from section overrides (e.g. loop_closure={...})."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML ({e})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    for section, values in overrides.items():
        data.setdefault(section, {}).update(values)
    try:
        return SlamConfig.model_validate(data)
    except ValidationError as e:
        where = f"{path}: " if path else ""
        problems = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
        raise ConfigError(f"{where}invalid config ({problems})") from None


def dump_config(config: SlamConfig) -> str:
    """The config as YAML (what `pse-slam dump-config` prints and the runner writes)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
