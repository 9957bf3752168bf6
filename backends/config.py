"""The estimators' configs: one model per backend, told apart by ``kind`` (``--backend`` sets it).

Fields whose best value depends on the sensor (a spinning LiDAR sees all around; KISS-ICP's steps
are correlated) default to None and are filled in once by ``pipeline.config.resolve``, so the
run folder's ``config.yaml`` holds the values that ran.
"""

from __future__ import annotations

from typing import Annotated, Literal, TypeVar, cast

from pydantic import BaseModel, ConfigDict, Field


_CONTROL_SCALE = ("Multiply every control covariance by this (logs that understate their odometry noise); None: 1, "
                  "and 0.15 for the EKF on a camera's odometry, whose steps state 6-7 times their errors' variance "
                  "(docs/backends.md, docs/cameras.md)")
_OBSERVATION_SCALE = "Multiply every observation covariance R by this (logs that misstate their sensor noise)"
_ASSOCIATION = ("Correspondence: known (the log's landmark ids; a camera's, its odometry's tracks), unknown (Mahalanobis), "
                "auto (known when the log has ids, and for a camera)")


class LoopClosureConfig(BaseModel):
    """Finding and verifying loop closures in LiDAR logs (``--backend graph``)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="Search for loop closures")
    keyframe_distance_m: float = Field(2.0, gt=0, description="Travel between keyframes (the places searched)")
    min_separation_s: float = Field(30.0, gt=0, description="A loop closes only with a keyframe at least this much older")
    rings: int = Field(20, ge=2, description="Scan Context rings")
    sectors: int = Field(60, ge=4, description="Scan Context sectors (the heading resolution is 360 / sectors degrees)")
    max_range_m: float = Field(60.0, gt=0, description="Scan Context radius")
    descriptor_threshold: float = Field(0.35, gt=0, le=2, description="Largest Scan Context distance of a candidate")
    ring_key_candidates: int = Field(10, ge=1, description="Old keyframes compared in full after the ring-key search")
    landmarks: bool = Field(False, description="Map poles and trunks as landmarks in the graph (bearing-range factors); "
                            "seeing one again after min_separation_s makes a loop candidate")
    landmark_gate_m: float = Field(1.0, gt=0, description="An observation joins the nearest mapped pole within this")
    landmark_min_sightings: int = Field(3, ge=1, description="Sightings before a pole joins the graph (probation)")
    landmark_height_sigma_m: float = Field(0.5, gt=0, description="Standard deviation of a pole foot's height")
    landmark_radius_tolerance_m: float = Field(
        0.15, ge=0, description="An observation joins a mapped pole only if their radii differ by at most this plus "
        "landmark_radius_sigmas of the observed radius's standard deviation")
    landmark_radius_sigmas: float = Field(3.0, ge=0, description="See landmark_radius_tolerance_m")
    landmark_huber_width: float = Field(
        1.345, gt=0, description="Width (in sigmas) of the Huber kernel on landmark factors: 1.345 keeps 95% of the "
        "least-squares efficiency on Gaussian residuals")
    max_verified: int = Field(3, ge=1, description="Most candidates verified by ICP per keyframe (the best descriptors first)")
    search_radius_m: float = Field(8.0, ge=0, description="Old keyframes this near the current estimate are candidates too")
    max_drift_fraction: float = Field(
        0.05, ge=0, description="A verified closure may disagree with the estimate by at most the search radius plus this "
        "fraction of the path travelled between the two keyframes (repetitive streets make matches elsewhere)")
    voxel_m: float = Field(0.5, gt=0, description="Voxel size of the clouds ICP registers")
    max_correspondence_m: float = Field(1.0, gt=0, description="ICP correspondence distance")
    min_fitness: float = Field(0.6, gt=0, le=1, description="Fewest of the sweep's points with a match in the old one")
    max_rmse_m: float = Field(0.45, gt=0, description="Largest RMS residual of the matched points")
    point_sigma_m: float = Field(0.1, gt=0, description="Residual sigma that scales ICP's information matrix")
    kernel: Literal["cauchy", "huber", "none"] = Field("cauchy", description="Robust kernel on loop factors, so a false closure "
        "does not wreck the map")
    kernel_width: float = Field(1.0, gt=0, description="Width of the robust kernel, in sigmas")


class ScanGraphConfig(BaseModel):
    """The pose graph of 2D laser logs (``--backend graph``): nodes, submaps, and the correlative
    search that matches each node's scan against them."""

    model_config = ConfigDict(extra="forbid")

    node_distance_m: float = Field(0.3, gt=0, description="Travel after which a scan becomes a graph node")
    node_angle_deg: float = Field(10.0, gt=0, description="Turn after which a scan becomes a graph node")
    submap_nodes: int = Field(25, ge=2, description="Nodes whose scans make one submap")
    resolution_m: float = Field(0.05, gt=0, description="Cell size of the submaps' likelihood fields")
    likelihood_sigma_m: float = Field(0.05, gt=0, description="Standard deviation of a return about the map's surfaces")
    block_cells: int = Field(8, ge=2, description="Branch and bound: offsets bounded together per axis")
    scan_voxel_m: float = Field(0.1, gt=0, description="A node's scan is thinned to this grid before it is matched")
    search_radius_m: float = Field(10.0, gt=0, description="Submaps whose nodes' centre lies this near the node's estimate "
        "are matched")
    max_loop_submaps: int = Field(2, ge=0, description="Older submaps (loop closures) matched per node at most, nearest first")
    linear_window_m: float = Field(0.5, gt=0, description="Search window (half width) around the estimate, before drift")
    angular_window_deg: float = Field(8.0, gt=0, description="Heading search window (half width), before drift")
    drift_fraction: float = Field(0.05, ge=0, description="The linear window grows by this fraction of the path travelled "
        "since the submap")
    heading_drift_deg_per_m: float = Field(1.0, ge=0, description="The heading window grows by this per metre of that path "
        "(turning on the spot drifts the heading too, without travel)")
    max_linear_window_m: float = Field(3.0, gt=0, description="Widest linear window")
    max_angular_window_deg: float = Field(30.0, gt=0, description="Widest heading window")
    min_score: float = Field(0.55, gt=0, lt=1, description="Lowest mean likelihood of a match against a submap")
    min_loop_score: float = Field(0.6, gt=0, lt=1, description="Lowest mean likelihood of a loop closure (an older submap)")
    min_inlier_share: float = Field(0.5, gt=0, le=1, description="Fewest of the scan's points ICP refinement must fit")
    max_refinement_cells: float = Field(2.0, gt=0, description="Geometric check: ICP may move the correlative pose at most "
        "this many cells (and this many heading steps)")
    constraint_sigma: tuple[float, float] = Field(
        (0.02, 0.5), description="Standard deviations added to every match's covariance: metres, degrees (what the fit's own "
        "covariance does not see: the submap's blur and its own drift)")
    control_sigma: tuple[float, float] = Field(
        (0.01, 0.2), description="Standard deviations added per metre travelled to the odometry between nodes: metres, degrees")
    kernel: Literal["cauchy", "huber", "none"] = Field("cauchy", description="Robust kernel on match factors, so a false "
        "match does not wreck the map")
    kernel_width: float = Field(1.0, gt=0, description="Width of the robust kernel, in sigmas")


class AdaptiveNoiseConfig(BaseModel):
    """Online estimates of how far the stated control and observation noise are off (``backend.adaptive.*``)."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["auto", "bank", "observation", "apply", "report", "none"] = Field(
        "auto", description="auto: bank on a landmark log with its ids hidden (the noise it states decides the "
        "association there), else report (a LiDAR or laser log's steps carry slamkit's own covariance); "
        "bank: a bank of the estimator's filters (EKF-SLAM or SEIF), one per control scale in control_scales, each "
        "applying its observation scales, the one the observations make most probable written (backends.noise_bank); "
        "observation: the observation scales applied, the control as stated; apply: both scales applied (mends a log "
        "that understates white noise; shrinks the noise of temporally correlated sightings such as Victoria Park's, "
        "docs/backends.md); "
        "report: estimated and reported in metrics.json (noise_scales); none: not estimated")
    control_scales: tuple[float, ...] = Field(
        (1.0, 3.16, 10.0, 31.6, 100.0), min_length=1, description="bank: the control variance scales tried (times the "
        "stated and control_covariance_scale), a half decade apart from the stated noise to a hundred times it")
    try_odometry_bias: bool = Field(
        True, description="bank: also run each control scale with the odometry-bias state (backend.odometry_bias), so the "
        "observations choose whether the odometry's heading drifts one way")
    prune_margin: float = Field(
        1000.0, gt=0, description="bank: a filter whose log-evidence falls this far (nats) behind the best's stops; "
        "sightings of a tree from frame to frame are correlated, so the evidence's ratios overstate and the margin is wide")
    bank_max_landmarks: int = Field(
        1500, ge=1, description="bank: once a filter maps this many landmarks only the best runs on (each EKF of the bank "
        "holds a full covariance, (2N)^2 numbers: ten of 1,500 landmarks hold 720 MB; ten SEIFs take ten times the time)")
    window: int = Field(300, ge=10, description="Observations in the exponential window the scales are estimated over")
    min_samples: int = Field(30, ge=1, description="Observations before the first estimate (the copies a misstated log "
        "makes until then stay in the map)")
    control_rate: float = Field(0.05, gt=0, le=1, description="Each frame moves the control scale by (mean NIS / 2)^rate")
    control_scale_bounds: tuple[float, float] = Field((0.1, 1000.0), description="The control variance scale's range")
    observation_scale_bounds: tuple[float, float] = Field(
        (0.01, 100.0), description="The range of each observation variance scale (along and across the ray)")
    nis_cap: float = Field(18.4, gt=0, description="An innovation's NIS counts at most this (the 0.9999 quantile of "
                           "chi-square 2): a wrong pairing may not drive the control scale")


class VisualEkfConfig(BaseModel):
    """EKF-SLAM of a camera log's 3D points (``--backend ekf`` on an RGB-D or stereo log, ``backend.visual.*``)."""

    model_config = ConfigDict(extra="forbid")

    max_landmarks: int = Field(
        300, ge=10, description="The local map's bound: beyond it the points seen longest ago leave the filter (marginalized) "
        "and stay in the map as they were, so a correction's cost depends on this, not on the log's length")
    max_new_per_keyframe: int = Field(80, ge=1, description="New points a keyframe adds, those with the smallest "
                                      "covariance first (the rest of its unpaired keypoints are not mapped)")
    max_hamming: int = Field(64, ge=0, le=256, description="Signature gate for binary descriptors (ORB): a keypoint may "
                             "pair with a map point at most this many bits apart")
    max_l2: float = Field(250.0, gt=0, description="Signature gate for float descriptors (SIFT, whose vectors OpenCV "
                          "scales to a norm of about 512): the largest Euclidean distance")
    descriptor_ratio: float = Field(
        0.8, gt=0, le=1, description="A keypoint paired by the filter (not by its track) is left out when its best "
        "descriptor among the points inside its gate is not below this share of the second best (Lowe's ratio test)")
    depth_sigma_scale: float = Field(
        3.0, gt=0, description="A keypoint's depth counts in this many of its stated sigmas, as in the odometry's "
        "refinement and the bundle adjustment: keypoints sit on edges and corners, where depth errs most")


class SubmapConfig(BaseModel):
    """EKF-SLAM in local maps of bounded size joined into one (``backend.submaps.*``, backends.submaps)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(False, description="Run the EKF in submaps: its cost per update then depends on the submap's "
                          "size, not on the whole map's")
    max_landmarks: int = Field(50, ge=2, description="A submap is closed, and a new one started where it ends, once it "
                               "holds this many landmarks")
    max_distance_m: float | None = Field(None, gt=0, description="... or once the path in it is this long (None: by "
                                         "landmarks only)")
    max_heading_sigma_deg: float = Field(
        1.0, gt=0, description="... or once the pose's heading sigma in it reaches this: a local map linearized at a pose "
        "this uncertain is biased, and the join cannot undo a bias (the map-joining rule of Tardos et al. 2002)")
    max_position_sigma_m: float = Field(0.5, gt=0, description="... or once the pose's position sigma in it reaches this")
    min_frames: int = Field(10, ge=1, description="A submap is closed by its pose's uncertainty only once it holds this "
                            "many frames: where every step is that uncertain the joined graph would grow as the full one")
    match_probability: float = Field(0.999, gt=0, lt=1, description="Ids hidden: a submap's landmark is the previous "
                                     "submap's inside this chi-square quantile of their exact joint covariance")
    loop_min_matches: int = Field(4, ge=2, description="Ids hidden: landmarks that one rigid motion must bring onto older "
                                  "parts of the map before a loop is closed")
    loop_joint_probability: float = Field(0.95, gt=0, lt=1, description="Ids hidden: the chi-square quantile a loop's "
                                          "pairs must stay inside together (joint compatibility under the frame's drift; "
                                          "the best of many hypotheses fits better than chance, so tighter than a pair's)")
    loop_search_m: tuple[float, float] = Field(
        (5.0, 50.0), description="Ids hidden: the radius searched around each landmark for older ones, at least and at "
        "most (between, three sigmas of the frame's drift since the map was last joined)")
    join_every: int = Field(20, ge=1, description="After a loop, the joined graph is solved once this many submaps have "
                            "closed since it was last solved (and always at the end): a loop only moves the submap's frame "
                            "onto the old map until then, so the cost of a join is spread over many submaps")
    join_growth: float = Field(0.5, ge=0, description="... and once the submaps closed since then are this share of "
                               "those joined then: each join is a batch solve over every submap, so joins spaced "
                               "geometrically cost a few times the last one in all (0: every join_every)")
    recover_paths: bool = Field(True, description="Once joined, each submap's path is solved again against the joined "
                                "map (its steps and sightings, the landmarks held fixed); False: the local filters' path")
    seed: int = Field(0, description="Seed of the loop search's random hypotheses")


class EkfConfig(BaseModel):
    """EKF-SLAM and EKF localization (``--backend ekf``, ``--set backend.KEY=VALUE``)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["ekf"] = Field("ekf", description="The estimator: none, ekf, graph, fastslam or seif (--backend)")
    map: str | None = Field(None, description="A landmarks.json (from a run): localize on this fixed map instead of mapping "
        "(EKF localization)")
    control_covariance_scale: float | None = Field(None, gt=0, description=_CONTROL_SCALE)
    observation_covariance_scale: float = Field(1.0, gt=0, description=_OBSERVATION_SCALE)
    odometry_alphas: tuple[float, float, float, float] = Field(
        (0.0, 0.0, 0.0, 0.0), description="Odometry motion model noise alpha1..alpha4 added to each control's covariance "
        "(rotation noise from rotation, from translation; translation noise from translation, from rotation)")
    odometry_bias: bool = Field(
        False, description="Estimate the odometry's systematic heading errors (a turn per metre driven, a scale on each "
        "turn) in the filter's state, so a drive whose heading drifts one way is corrected (backends.odometry_bias)")
    odometry_bias_sigma: tuple[float, float] = Field(
        (0.005, 0.05), description="Prior standard deviations of the heading bias: rad per metre driven, and the turn scale")
    odometry_bias_walk: tuple[float, float] = Field(
        (1e-5, 1e-4), description="Random walk of the heading bias per square-root metre driven (the same two units)")
    first_estimate_jacobians: bool = Field(True, description="Linearize at first estimates (FEJ-EKF) so the filter stays "
        "consistent")
    adaptive: AdaptiveNoiseConfig = Field(default_factory=AdaptiveNoiseConfig, description="Noise scales estimated "
        "online from the innovations (backends.noise_adaptation)")
    submaps: SubmapConfig = Field(default_factory=SubmapConfig, description="Local maps of bounded size joined into one "
                                  "(backends.submaps)")
    visual: VisualEkfConfig = Field(default_factory=VisualEkfConfig, description="Camera logs: the local map of 3D points "
                                    "(backends.visual_ekf)")
    association: Literal["auto", "known", "unknown"] = Field("auto", description=_ASSOCIATION)
    known_gate_probability: float | None = Field(
        None, gt=0, lt=1, description="Known correspondence: reject an observation beyond this chi-square quantile of its id's "
        "landmark as a wrong id (off by default: after a long loop true revisits reach D^2 of 80)")
    joint_compatibility: bool = Field(
        False, description="Unknown correspondence by JCBB instead of one-by-one maximum likelihood")
    gate_probability: float = Field(0.999, gt=0, lt=1, description="Chi-square gate: an observation may pair with a landmark "
        "inside this quantile")
    new_landmark_probability: float = Field(
        0.999999, gt=0, lt=1,
        description="alpha: beyond this chi-square quantile of every landmark an observation starts a new one")
    joint_probability: float = Field(
        0.99, gt=0, lt=1, description="JCBB: chi-square quantile a joint hypothesis must stay inside")
    min_sightings: int = Field(2, ge=1, description="Probation: sightings before a candidate landmark counts as confirmed")
    candidate_sightings: int = Field(
        3, ge=1, description="Ambiguous observations (between the gate and alpha) wait outside the map until this many agree")
    candidate_max_age: int = Field(30, ge=1, description="Frames an ambiguous candidate waits for its next sighting before it "
        "expires")
    existence_hit: float = Field(1.0, gt=0, description="Existence log-odds added per sighting")
    existence_miss: float = Field(0.35, ge=0, description="Existence log-odds taken per scan where the landmark was expected in "
        "view but not seen")
    existence_max: float = Field(4.0, gt=0, description="Cap on the existence log-odds (so a landmark that vanishes is removed "
        "in time)")
    existence_remove: float = Field(-1.0, description="A landmark whose existence log-odds falls below this is removed")
    view_range_m: float | None = Field(
        None, gt=0, description="Landmarks nearer than this (and inside the field of view) are expected to be seen; None: "
        "15 m, or for a spinning LiDAR 0.8 of the pole extractor's range")
    view_fov_deg: float | None = Field(
        None, gt=0, le=360, description="Field of view, centred ahead, where landmarks are expected to be seen; None: 160 "
        "degrees, or 360 for a spinning LiDAR")
    use_signature: bool = Field(True, description="Use observation signatures (e.g. trunk radius) in association when they are "
        "given")
    bearing_only: bool = Field(
        False, description="EKF: use only each observation's bearing (its range dropped, as a camera or a direction finder "
        "sees); landmarks get delayed initialization; needs known correspondence")
    bearing_min_parallax_deg: float = Field(
        30.0, gt=0, lt=90, description="Bearing-only: the angle between a landmark's first ray and a later one that initializes "
            "it")
    bearing_anchor_max_frames: int = Field(
        300, ge=1, description="Bearing-only: frames a first sighting waits for enough parallax before it is taken again from "
            "the pose then")


class VisualGraphConfig(BaseModel):
    """Bundle adjustment of a camera log's keyframes and points, and its loop closures (``--backend graph``)."""

    model_config = ConfigDict(extra="forbid")

    min_keyframes_per_point: int = Field(
        2, ge=1, description="A map point joins the graph once this many keyframes observed it (one observation "
        "with depth fixes a point but tells nothing of the poses)")
    huber_sigmas: float = Field(
        2.8, gt=0, description="Image residuals beyond this many sigmas weigh less (Huber; 2.8 is the 95% quantile of "
        "a stereo observation's three coordinates, as ORB-SLAM's)")
    depth_sigma_scale: float = Field(
        3.0, gt=0, description="A keypoint's depth (its right-image coordinate) counts in this many of its stated "
        "sigmas, as in the odometry's refinement (odometry.visual.depth_residual_sigma_scale): keypoints sit on edges "
        "and corners, where depth and disparity err most")
    virtual_baseline_m: float = Field(
        0.08, gt=0, description="RGB-D: a keypoint's depth enters as the right image of a stereo pair of this baseline "
        "(ORB-SLAM2's device for Kinect-like cameras)")
    loop_closure: bool = Field(True, description="Search each keyframe for places seen before")
    loop_min_keyframes_apart: int = Field(
        30, ge=1, description="A loop closes only with a keyframe at least this many keyframes older")
    loop_candidates: int = Field(3, ge=1, description="The places most alike by their descriptors that are verified by PnP")
    loop_min_inliers: int = Field(40, ge=6, description="PnP inliers a place needs to close a loop")
    loop_kernel_width: float = Field(1.0, gt=0, description="Cauchy kernel width of a loop factor (sigmas)")


class GraphConfig(BaseModel):
    """Graph SLAM with GTSAM (``--backend graph``): landmark logs with their ids, LiDAR and 2D laser logs with
    loop closure, camera logs by bundle adjustment."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["graph"] = Field("graph", description="The estimator: none, ekf, graph, fastslam or seif (--backend)")
    loop: LoopClosureConfig = Field(default_factory=LoopClosureConfig, description="Loop closure of LiDAR logs")
    scan: ScanGraphConfig = Field(default_factory=ScanGraphConfig, description="The pose graph of 2D laser logs")
    visual: VisualGraphConfig = Field(default_factory=VisualGraphConfig, description="Bundle adjustment of camera logs")
    control_covariance_scale: float | None = Field(None, gt=0, description=_CONTROL_SCALE)
    observation_covariance_scale: float = Field(1.0, gt=0, description=_OBSERVATION_SCALE)
    association: Literal["auto", "known", "unknown"] = Field(
        "auto", description=_ASSOCIATION + "; a landmark log's graph needs known")


class FastSlamConfig(BaseModel):
    """FastSLAM 2.0 or 1.0 (``--backend fastslam``): a particle filter over paths with one EKF per landmark
    and particle, and data association per particle."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["fastslam"] = Field("fastslam", description="The estimator: none, ekf, graph, fastslam or seif (--backend)")
    version: Literal[1, 2] = Field(
        2, description="2: poses drawn from the proposal given the observations (Montemerlo et al. 2003); 1: from "
        "the motion model alone")
    particles: int = Field(100, ge=1, description="Particles")
    resample_share: float = Field(
        0.5, gt=0, le=1, description="Resample when the effective sample size falls below this share of the particles")
    seed: int = Field(0, description="Seed of the particles' draws (the same seed gives the same run)")
    chunk_landmarks: int = Field(
        16, ge=1, description="Landmarks per shared chunk of the particles' maps (copied when a particle writes to a "
        "chunk it shares)")
    control_covariance_scale: float | None = Field(None, gt=0, description=_CONTROL_SCALE)
    observation_covariance_scale: float = Field(1.0, gt=0, description=_OBSERVATION_SCALE)
    adaptive_noise: bool = Field(
        True, description="Scale the control noise up online while the innovations of mapped landmarks exceed their "
        "predicted spread (covariance matching; reported as noise_scales in the metrics)")
    adaptive_rate: float = Field(0.02, gt=0, le=1, description="Each innovation moves the scale by (NIS / 2)^rate")
    max_noise_scale: float = Field(1000.0, ge=1, description="The most the control noise is scaled up")
    robust_probability: float | None = Field(
        None, gt=0, lt=1, description="An innovation beyond this chi-square quantile of its prediction is weighed as if "
        "its noise were proportionally larger (wrong ids, far loops); None: off (on the simulated loop it doubled the "
        "path's error, docs/backends.md)")
    association: Literal["auto", "known", "unknown"] = Field("auto", description=_ASSOCIATION)
    gate_probability: float = Field(0.999, gt=0, lt=1, description="Chi-square gate: an observation may pair with a "
                                    "landmark of its particle inside this quantile")
    new_landmark_probability: float = Field(
        0.999999, gt=0, lt=1,
        description="Beyond this chi-square quantile of every landmark of its particle an observation starts a new one")
    candidate_radius_m: float = Field(
        10.0, gt=0, description="Only landmarks this close to where some particle puts an observation are scored for it")
    min_sightings: int = Field(2, ge=1, description="Sightings before a landmark counts as confirmed (and is never removed)")
    existence_hit: float = Field(1.0, gt=0, description="Existence log-odds added per sighting")
    existence_miss: float = Field(0.35, ge=0, description="Existence log-odds taken per scan where the landmark was "
                                  "expected in view but not seen")
    existence_max: float = Field(4.0, gt=0, description="Cap on the existence log-odds")
    existence_remove: float = Field(-1.0, description="An unconfirmed landmark whose existence falls below this is removed")
    view_range_m: float | None = Field(
        None, gt=0, description="Range within which landmarks are expected to be seen; None: as for the EKF")
    view_fov_deg: float | None = Field(
        None, gt=0, le=360, description="Field of view, centred ahead, where landmarks are expected; None: as for the EKF")


class SeifConfig(BaseModel):
    """The sparse extended information filter (``--backend seif``, ``--set backend.KEY=VALUE``)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["seif"] = Field("seif", description="The estimator: none, ekf, graph, fastslam or seif (--backend)")
    max_active: int = Field(40, ge=1, description="Landmarks linked to the pose at most; beyond, the most weakly linked "
                            "are deactivated (sparsification): the cost of every update depends on this, not on the map; "
                            "fewer make each deactivation's approximation count for more (docs/backends.md, SEIF)")
    sparsification: Literal["weakest_links", "relocalization"] = Field(
        "weakest_links", description="How the pose is unlinked from landmarks beyond max_active: weakest_links, the "
        "book's approximation on the most weakly linked (overconfident); relocalization, ESEIF's exact marginalization of "
        "the pose and its relocalization from two sightings held back (conservative; the book's where a frame has fewer)")
    relax_per_frame: int = Field(20, ge=0, description="Passive landmarks whose mean is relaxed each frame (Gauss-Seidel, "
                                 "round robin): the amortized mean recovery")
    first_estimate_jacobians: bool = Field(True, description="Linearize at first estimates (FEJ), as the EKF does: "
                                           "linearized at the mean, Victoria Park's map is 25 m off for either filter")
    final_solve: bool = Field(True, description="At the end, solve the information form for its exact mean (one sparse "
                              "solve) before the map is written")
    marginal_covariance_limit: int = Field(
        2000, ge=0, description="Up to this many landmarks their marginal covariances come from Omega's inverse; beyond, "
        "each landmark's conditional covariance (its own block's inverse: smaller than the marginal)")
    control_covariance_scale: float | None = Field(None, gt=0, description=_CONTROL_SCALE)
    observation_covariance_scale: float = Field(1.0, gt=0, description=_OBSERVATION_SCALE)
    association: Literal["auto", "known", "unknown"] = Field("auto", description=_ASSOCIATION)
    gate_probability: float = Field(0.999, gt=0, lt=1, description="Chi-square gate: an observation may pair with a "
                                    "landmark inside this quantile (of the Markov blanket's covariance)")
    new_landmark_probability: float = Field(
        0.999999, gt=0, lt=1,
        description="Beyond this chi-square quantile of every landmark an observation starts a new one")
    candidate_radius_m: float = Field(
        10.0, gt=0, description="Only landmarks whose mean is this close to where the observation puts it are scored")
    adaptive: AdaptiveNoiseConfig = Field(default_factory=AdaptiveNoiseConfig, description="Noise scales estimated "
        "online from the innovations, and with the ids hidden the bank of filters over the control scale, as the EKF's "
        "(backends.noise_adaptation, backends.noise_bank; no odometry-bias state)")


class NoBackendConfig(BaseModel):
    """No estimator: the odometry is the estimate (``--backend none``)."""

    model_config = ConfigDict(extra="forbid")

    kind: Literal["none"] = Field("none", description="The estimator: none, ekf, graph, fastslam or seif (--backend)")


BackendConfig = Annotated[NoBackendConfig | EkfConfig | GraphConfig | FastSlamConfig | SeifConfig,
                          Field(discriminator="kind")]


C = TypeVar("C", bound=EkfConfig | GraphConfig | FastSlamConfig | SeifConfig)
_CAMERA_CONTROL_SCALE = 0.15  # the visual odometry's steps: NEES 0.84 and 1.02 of 6 on the simulated walks (docs/cameras.md)
_LIDAR_VIEW_SHARE = 0.8  # landmarks are expected out to a little short of the pole extractor's range


def with_sensor_defaults(config: C, spinning_lidar: bool, pole_range_m: float, camera: bool = False) -> C:
    """``config`` with every sensor-dependent field that is None set for the sensor: for a spinning
    LiDAR the view all around out to most of the pole range; for the EKF on a camera the control
    scale of its odometry's overstated steps; else a forward 160-degree view of 15 m; the controls
    as stated but on a camera."""
    changes: dict = {}
    if config.control_covariance_scale is None:
        changes["control_covariance_scale"] = _CAMERA_CONTROL_SCALE if camera and isinstance(config, EkfConfig) else 1.0
    if isinstance(ekf := config, EkfConfig | FastSlamConfig):
        if ekf.view_fov_deg is None:
            changes["view_fov_deg"] = 360.0 if spinning_lidar else 160.0
        if ekf.view_range_m is None:
            changes["view_range_m"] = _LIDAR_VIEW_SHARE * pole_range_m if spinning_lidar else 15.0
    return cast(C, config.model_copy(update=changes)) if changes else config
