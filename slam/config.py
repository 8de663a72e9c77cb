"""Typed, nested, closed configuration.

One pydantic model per component under one root, ``extra="forbid"`` at every level (a typo fails
loudly) and frozen (nothing is changed after construction). ``slam-app config`` prints the
defaults as YAML; every run folder gets the resolved config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from slam.errors import ConfigError


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetConfig(_Closed):
    """How a dataset folder is read."""

    format: str = Field("auto", description="layout name, or 'auto' to guess it from the folder")
    prefetch: int = Field(
        8, ge=0, description="frames decoded ahead of tracking and of fusion on a second thread (0: none)"
    )
    stride: int = Field(1, ge=1, description="keep every n-th frame")
    first: int = Field(0, ge=0, description="first frame index (before the stride)")
    last: Optional[int] = Field(None, ge=0, description="last frame index, inclusive; none = end")
    max_depth: Optional[float] = Field(
        None, gt=0, description="depth beyond this many metres is set invalid; none = keep all"
    )
    depth_scale: Optional[float] = Field(
        None, gt=0, description="raw depth units per metre; none = the layout's default"
    )
    undistort: bool = Field(
        True, description="undistort frames on load when the camera has distortion coefficients"
    )
    association_max_dt: float = Field(
        0.02, gt=0, description="max seconds between associated colour, depth and ground truth"
    )
    depth_time_offset: float = Field(
        0.0,
        description="seconds added to a depth stamp (TUM layout) to give the time the depth image was taken, "
                    "where ground_truth_at: depth looks the ground truth up (colour and depth are still "
                    "associated by their stamps as listed): a sensor's depth latency. Measured on "
                    "tum_fr1_rpy: -0.030 (its depth images were taken ~30 ms before their stamps; colour "
                    "agrees with the motion capture within 5 ms); benchmarks/rpy_edge_error.py measures it",
    )
    ground_truth_at: Literal["colour", "depth"] = Field(
        "colour",
        description="the ground-truth pose of a frame: the sample nearest its colour stamp (the TUM "
                    "convention, what evo compares), or interpolated at the time its depth image was "
                    "taken (what depth-driven tracking and loop edges measure; judges loop edges fairly "
                    "under fast motion)",
    )
    max_skipped_fraction: float = Field(
        0.1, ge=0, le=1, description="more unusable frames than this fraction is an error"
    )


class TrackingConfig(_Closed):
    """How frames are tracked and keyframes chosen."""

    scale: float = Field(0.5, gt=0, le=1, description="image scale used for tracking (0.5: 640x480 -> 320x240)")
    method: Literal["point_to_plane", "hybrid"] = Field("point_to_plane", description="dense refinement loss")
    voxel_size: float = Field(0.01, gt=0, description="voxel of the local tracking model (m)")
    block_resolution: int = Field(
        8, ge=4, le=32,
        description="voxels per block edge of the tracking model (8: blocks hug the surface's "
                    "truncation band; at 16 a frame's integration took twice as long)",
    )
    block_count: int = Field(
        16000, gt=0,
        description="voxel blocks first allocated for the tracking model (it grows as needed; "
                    "a block holds block_resolution^3 x 8 bytes, 4 KiB at 8, x 20 with hybrid's colour)",
    )
    depth_min: float = Field(0.1, ge=0, description="nearest depth used (m)")
    depth_max: float = Field(4.0, gt=0, description="farthest depth used (m)")
    trunc_voxel_multiplier: float = Field(8.0, gt=0, description="TSDF truncation in voxels")
    odometry_distance: float = Field(
        0.035, gt=0,
        description="max point distance for dense correspondences (m). 3.5 cm rather than Open3D's 7: "
                    "tracking only, tum_fr1_rpy 0.031 -> 0.026 m, every rendered walk better; 2.5 cm "
                    "loses the real sequence's fast turns (0.050 m)")
    odometry_iterations: list[int] = Field(
        [6], min_length=1,
        description="dense iterations per pyramid level, coarsest level first, as Open3D's multi-scale "
                    "odometry takes them (one entry: the tracking resolution alone, no pyramid). Open3D's "
                    "default 10/5/3 is 10 at 80x60, 5 at 160x120 and 3 at 320x240 when tracking at 320x240. "
                    "From the motion guess the coarse levels did harm: 6 at the tracking resolution alone "
                    "against 5/3/2 (sessions 11-13), tracking only, tum_fr1_rpy ATE 0.0346 -> 0.0305 m, and "
                    "the summed error of the steps more than 1 cm off fell on 8 of the 9 rendered data "
                    "(benchmarks/README.md, session 14), for 7 % more tracking time (11.1 -> 11.9 s)",
    )
    guess: Literal["optical_flow", "sift"] = Field(
        "optical_flow",
        description="motion guess before the dense step: corners of the previous frame followed "
                    "by pyramidal Lucas-Kanade flow (SIFT matches where the flow finds no pose), "
                    "or SIFT matches alone; then PnP with RANSAC on the previous frame's depth",
    )
    features: int = Field(
        300, ge=0,
        description="corners per frame for the optical flow (guess: optical_flow); 0 disables "
                    "the motion guess altogether",
    )
    guess_anchor: bool = Field(
        True,
        description="optical_flow: the guess is PnP against an anchor frame's depth, its corners "
                    "followed through the frames after it (renewed when half its tracks are gone), "
                    "instead of against the previous frame's (chained frame to frame, whose error grows "
                    "along a wall, where the dense step keeps the guess's weak directions); the chained "
                    "guess stays the fallback, and a dense pose agreeing with it is kept",
    )
    sift_features: int = Field(
        800, ge=1, description="SIFT keypoints per frame where SIFT is used (guess: sift, or the "
                               "fallback when the optical flow finds no pose)",
    )
    ratio_test: float = Field(0.8, gt=0, le=1)
    pnp_reprojection_px: float = Field(2.0, gt=0)
    pnp_min_inliers: int = Field(10, ge=6)
    min_fitness: float = Field(0.3, ge=0, le=1, description="dense fitness below this is a failed step")
    max_speed: float = Field(2.0, gt=0, description="plausible camera speed, m/s")
    max_angular_speed: float = Field(360.0, gt=0, description="plausible rotation rate, deg/s")
    remap_coupling_max_m: float = Field(
        0.0, ge=0,
        description="on a degenerate frame the rotation comes from the feature guess, applied about the "
                    "reference's origin, which swings the surfaces ahead off the position they pinned: with "
                    "this > 0 the pinned translation is re-solved for that rotation from the reference's "
                    "point-to-plane information, by at most this much (m). Measured at 0.01 (session 12): "
                    "tracking alone better or level on 9 of 10 datasets (the demo's frames 0.104 -> 0.091 m, "
                    "the rendered walks 1-13 % lower, tum_fr1_rpy 0.0346 -> 0.0347; the office walk at 640x480 "
                    "0.080 -> 0.093), but with loop closure mixed: hierarchical on the demo 0.042 -> 0.055 m, on the office walk "
                    "0.0297 -> 0.0303 m, on the apartment walk 0.085 -> 0.069 m. 0 (default) = not re-solved",
    )
    max_guess_translation: float = Field(0.10, gt=0, description="dense result may differ from the feature guess by this (m)")
    max_guess_rotation: float = Field(5.0, gt=0, description="... and by this (deg)")
    degenerate_max_reprojection_px: float = Field(
        0.0, ge=0,
        description="on a degenerate frame with an anchored guess, the dense result must reproject the "
                    "anchor's feature tracks within this many pixels (RMS) of the guess's own error, else "
                    "the guess is the pose (status features); 0: no such check. At 5 px tracking alone was "
                    "better on every rendered walk it changed (tum_fr1_rpy and the 640x480 office walk "
                    "unchanged), but with loop closure mixed (benchmarks/README.md), so it is off",
    )
    min_conditioning: float = Field(
        0.02, ge=0, lt=1,
        description="a translation the reference's surfaces pin with less than this fraction of "
                    "the strongest point-to-plane information (eigenvalues of sum n n^T, normals "
                    "over 8 pixels: a single wall, a floor, a corridor) is taken from the feature "
                    "guess instead, with the rotation (status 'degenerate'), or the frame is lost "
                    "without one. Measured: a textured wall alone with 2 mm noise 0.0003-0.0044, the "
                    "low-texture tum_fr3_cabinet 0.011 and up, tum_fr1_rpy's desk 0.013 and up; on the "
                    "rendered office walk (320x240, 10 Hz) dense steps at 0.005-0.02 were 11-15 mm off "
                    "on average, remapped ones 3.6 mm: its ATE 0.56-0.72 m at 0.005, 0.17-0.28 m at 0.02 "
                    "(three subsamplings); tum_fr1_rpy 0.035 / 0.036 m; the cabinet's sparse keyframes lose "
                    "33 frames instead of 2 (ATE 1.01 / 0.96 m)",
    )
    min_valid_depth: float = Field(0.05, ge=0, le=1, description="frames with less valid depth (fraction of pixels) are not fused")
    max_lost_frames: int = Field(5, ge=0, description="consecutive failed frames before a new segment starts")
    relocalise: bool = Field(
        True,
        description="a frame the tracker cannot place is registered against the last frame it placed "
                    "with loop verification's pipeline (RootSIFT, ASIFT, PnP, ICP and the verify gates; "
                    "slam.frontend.relocalise) before it is called lost: sparse or dropped frames, "
                    "low texture. Costs about 20 reference odometry frame times a try at 640x480 (the features of one or both frames). Measured on "
                    "tum_fr3_cabinet_keyframes: see benchmarks/README.md, session 21",
    )
    relocalise_max_gap: int = Field(
        2, ge=1,
        description="relocalisation is tried on the frames at most this many after the last placed one "
                    "(then they are lost without trying): on the cabinet's keyframes consecutive frames "
                    "register 34 times in 57, frames two apart 9 in 56, and every one placed in a run was "
                    "one frame after the last; each try costs the frame's features",
    )
    relocalise_icp_iterations: list[int] = Field(
        [9], min_length=1,
        description="the relocalisation's dense ICP iterations per pyramid level, coarsest first (the "
                    "verifier's own icp_iterations is [6, 3]): one level, because Open3D's hybrid odometry "
                    "over an image pyramid is not repeatable (measured: the same call on freshly made images "
                    "gives one of two results ~1e-9 apart, which the tracking then grows), at one level it is",
    )
    relocalise_scale: float = Field(
        1.0, gt=0, le=1,
        description="image scale of the relocalisation (1: the input's; on the cabinet's 640x480 "
                    "frames 34 of 57 consecutive pairs register at 1, 22 at 0.5)",
    )
    reference_max_gap: int = Field(
        10, ge=1,
        description="frames are tracked against a raycast of the tracking model taken at the "
                    "last keyframe; it is renewed (the frame fused, the model raycast) at every "
                    "keyframe and after this many frames",
    )
    reference_delay: int = Field(
        0, ge=0,
        description="frames still tracked against the previous reference after a renewal is asked "
                    "for, while the model is fused and raycast (on the worker process, "
                    "model_worker); a fixed schedule, so the trajectory does not depend on timing. "
                    "0: the next frame waits for it. Measured on this 2-core machine with the worker: "
                    "tracking tum_fr1_rpy (preloaded) 7 % faster at 1 and 20 % at 2, ATE 0.0352 -> "
                    "0.0356 / 0.0373 m; the whole office walk 0.062 -> 0.120 m at 1",
    )
    model_worker: bool = Field(
        False,
        description="fuse and raycast the tracking model in a worker process beside the tracking "
                    "(Open3D holds the GIL, so a thread cannot overlap it); the same trajectory as "
                    "in this process, bit for bit. Off by default: on 2 cores it competes with "
                    "frame decoding, and `process` was 3 % slower with it (delay 1); for machines "
                    "with more cores, with reference_delay >= 1",
    )
    keyframe_translation: float = Field(0.10, gt=0, description="new keyframe after this much motion (m)")
    keyframe_rotation: float = Field(10.0, gt=0, description="... or this much rotation (deg)")
    keyframe_max_gap: int = Field(30, ge=1, description="... or after this many frames")
    keyframe_scale: float = Field(0.5, gt=0, le=1, description="image scale stored with each keyframe")


class PoseGraphConfig(_Closed):
    """How the keyframe pose graph is optimised (Open3D global optimisation, LM + line process)."""

    max_correspondence_distance: float = Field(
        0.07, gt=0,
        description="Open3D's max_correspondence_distance (m): sets the line-process scale mu "
                    "that decides when a loop edge is an outlier (the depth_diff_max of Open3D's "
                    "reconstruction system, which uses 0.07)",
    )
    edge_prune_threshold: float = Field(
        0.25, gt=0, lt=1, description="loop edges whose line-process weight ends below this are pruned"
    )
    preference_loop_closure: float = Field(
        1.0, gt=0,
        description="scales the line-process threshold: a loop is pruned when it disagrees with "
                    "the rest of the graph by more than ~sqrt(preference) * "
                    "max_correspondence_distance of point displacement (7 cm at 1.0). Open3D "
                    "suggests 0.1 for frame-level graphs within a 100-frame fragment, where edges "
                    "agree to millimetres; on a whole-sequence keyframe graph 0.1 (2.2 cm) pruned "
                    "90 % of the correct loops in the fr2_desk test (1 deg / 2 cm odometry noise), "
                    "1.0 keeps ~90 % and still prunes every gross (>= 0.3 m) wrong loop",
    )
    reference_node: int = Field(0, ge=0, description="keyframe whose pose is held fixed")
    segment_link_information: float = Field(
        1e-3, gt=0,
        description="information scale of a segment_link edge (a link across a tracking break, "
                    "its relative pose only a prediction): keeps the graph connected while "
                    "letting loops place the segments",
    )
    max_iterations: int = Field(100, ge=1, description="LM iterations per optimisation pass")
    graduated_steps: int = Field(
        3, ge=0,
        description="extra optimisation passes before the final one, with the correspondence "
                    "distance widened by graduated_factor**k, so loops that close a large drift "
                    "are not pruned on their initial residual; 0 = plain Open3D",
    )
    graduated_factor: float = Field(4.0, gt=1, description="widening of the kernel per graduated step")
    max_loop_residual_m: float = Field(
        0.05, gt=0,
        description="after optimisation, a kept loop edge off the optimised poses by more than this "
                    "(m) is removed and the graph re-optimised (RTAB-Map's RGBD/OptimizeMaxError idea)",
    )
    max_loop_residual_deg: float = Field(2.0, gt=0, description="... or by more than this (deg)")
    max_loop_residual_sigmas: float = Field(
        3.0, gt=0,
        description="... and by more than this many of its own standard deviations (from its information "
                    "matrix; RTAB-Map's OptimizeMaxError ratio)",
    )
    information: Literal["calibrated", "correspondences"] = Field(
        "calibrated",
        description="edge weights: 'calibrated' = inverse covariances, the odometry's from the model "
                    "below and each loop's from its measured accuracy (verify.edge_sigma_*), so loops "
                    "pull only as far as they are more accurate than the odometry between their "
                    "keyframes; 'correspondences' = the registrations' raw point-count information "
                    "(Open3D's reconstruction system), which trusts every edge far beyond its accuracy",
    )
    odometry_sigma_m: float = Field(
        0.004, gt=0,
        description="odometry model: translation standard deviation of one keyframe step (m), plus ...",
    )
    odometry_sigma_per_m: float = Field(0.05, ge=0, description="... this fraction of the step's distance")
    odometry_sigma_deg: float = Field(
        0.15, gt=0, description="odometry model: rotation standard deviation of one keyframe step (deg), plus ..."
    )
    odometry_sigma_per_deg: float = Field(0.02, ge=0, description="... this fraction of the step's rotation")
    loop_consistency: Literal["none", "odometry", "pcm"] = Field(
        "pcm",
        description="which verified loops enter the graph (slam.backend.acceptance): 'odometry' = those "
                    "whose relative pose agrees with the odometry chain within the two uncertainties "
                    "(chi-square test); 'pcm' = those, and only the largest set of loops that agree "
                    "with each other pairwise (PCM, Mangelson et al. 2018); 'none' = every verified loop",
    )
    consistency_confidence: float = Field(
        0.99, gt=0, lt=1, description="confidence of the chi-square bound (6 degrees of freedom) of those tests"
    )
    loop_share_radius: int = Field(
        0, ge=0,
        description="loop edges whose two ends are both within this many keyframes of another loop's see the same "
                    "pair of places, and their errors are correlated (the same surfaces, the same calibration "
                    "error), not independent: with a radius, each enters the graph with 1/n of its information, "
                    "n = the loops in that neighbourhood (itself included), so a cluster of n weighs what one of "
                    "its edges would. The consistency tests and the residual check still use each edge's own "
                    "accuracy. 0 (default) = every loop counted as independent: measured with 6 on the same "
                    "verified loops (benchmarks/README.md), it helped the rendered office with an unregistered "
                    "Kinect (hierarchical 0.118 -> 0.110 m) and the demo, but cost 1-2 % on tum_fr1_rpy and "
                    "2-7 % on the full rendered office walk",
    )


class MappingConfig(_Closed):
    """How frames are fused into the TSDF map and the mesh extracted."""

    voxel_size: float = Field(0.01, gt=0, description="TSDF voxel edge (m)")
    block_resolution: int = Field(
        8, ge=4, le=32,
        description="voxels per block edge (8: blocks hug the truncation band around the surface; "
                    "measured on tum_fr1_rpy, 16 took twice as long to integrate a frame)",
    )
    block_count: int = Field(
        16000, ge=16,
        description="voxel blocks allocated at the start; the hash map grows when needed "
                    "(each block is block_resolution**3 * 12 bytes, 6 KiB at 8, 48 KiB at 16)",
    )
    depth_min: float = Field(0.1, ge=0, description="nearer depth is ignored (m)")
    depth_max: float = Field(3.0, gt=0, description="farther depth is ignored (m)")
    trunc_voxel_multiplier: float = Field(
        4.0, gt=0,
        description="TSDF truncation, in voxels (Open3D's examples use 8). Measured with "
                    "benchmarks/fusion_quality.py (session 19): at 4 the integration takes 20-38 % less "
                    "time (fewer blocks in the band) for a mesh as accurate and complete against the "
                    "rendered office's true surfaces (p99 15 against 30 mm, ideal sensor) that explains "
                    "the fused depth as well or better (tum_fr1_rpy at its SLAM poses: 78.4 against 77.0 % "
                    "of pixels within 2 cm)",
    )
    weight_threshold: float = Field(
        1.0, gt=0,
        description="a voxel is meshed when its weight (fused frames that saw it) is above this: "
                    "1.0 needs 2 views (drops single-frame outliers), 0.5 meshes single views, "
                    "Open3D's 3.0 needs 4",
    )
    integrate_every: int = Field(1, ge=1, description="fuse() integrates every n-th frame")
    scale: float = Field(1.0, gt=0, le=1, description="image scale used for fusion (0.5: 640x480 -> 320x240)")


class LoopEvalConfig(_Closed):
    """How ground-truth loop pairs are defined and loop candidates are scored
    (:mod:`slam.eval.loops`).

    A pair of keyframes (i, j) is a ground-truth loop when both have a ground-truth pose, they are
    more than ``exclusion_s`` apart in time, their camera centres are within ``radius`` and they
    really see the same surfaces (view overlap of at least ``min_overlap``).
    """

    exclusion_s: float = Field(
        10.0, ge=0, description="temporal exclusion window (s): pairs this close in time are never loops"
    )
    radius: float = Field(
        4.0, gt=0,
        description="camera centres must be within this distance (m). Measured: at head height two "
                    "cameras facing each other only share view beyond ~3 m, so a smaller radius makes "
                    "opposite-direction loops impossible by definition",
    )
    min_overlap: float = Field(
        0.2, gt=0, le=1, description="view overlap (fraction of reprojected depth pixels seen) needed"
    )
    overlap_mode: Literal["min", "max"] = Field(
        "min",
        description="how the two directed overlaps (i in j, j in i) combine: 'min' (both must see "
                    "each other, conservative) or 'max' (either)",
    )
    depth_tolerance: float = Field(
        0.1, gt=0, lt=1, description="relative depth agreement of a reprojected point (0.1 = 10 %)"
    )
    stride: int = Field(4, ge=1, description="every stride-th pixel of the keyframe depth is reprojected")
    angle_bins: tuple[tuple[float, float], ...] = Field(
        ((0.0, 30.0), (30.0, 60.0), (60.0, 90.0), (90.0, 180.0)),
        description="view-angle bins (degrees, [lo, hi), the last one closed) for recall by view angle",
    )
    edge_max_error_m: float = Field(
        0.10, gt=0, description="a verified loop edge is false when its relative pose is off the ground truth by more (m)"
    )
    edge_max_error_deg: float = Field(5.0, gt=0, description="... or by more than this (deg)")

    @field_validator("angle_bins")
    @classmethod
    def _check_angle_bins(cls, bins: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
        if not bins:
            raise ValueError("at least one view-angle bin is needed")
        previous_hi = 0.0
        for lo, hi in bins:
            if not 0.0 <= lo < hi <= 180.0:
                raise ValueError(f"bin ({lo}, {hi}) must satisfy 0 <= lo < hi <= 180")
            if lo < previous_hi:
                raise ValueError(f"bins must be sorted and must not overlap, ({lo}, {hi}) does")
            previous_hi = hi
        return bins


class HierarchicalConfig(_Closed):
    """The paper's detector: KMeans + elbow -> sequences -> sequence descriptors -> sequence
    graph -> frame pairs inside linked sequences (``slam.frontend.loops.hierarchical``)."""

    seed: int = Field(0, description="seeds KMeans, PCA and the threshold sampling")
    k_selection: Union[Literal["elbow", "silhouette"], int] = Field(
        "elbow",
        description="how K is chosen over k_min..k_max: 'elbow' (kneedle point of the inertia "
                    "curve), 'silhouette' (best mean silhouette), or a fixed K",
    )
    k_min: int = Field(2, ge=1, description="smallest K tried")
    k_max: int = Field(
        20, ge=1, validate_default=True,
        description="largest K tried (capped by the number of distinct keyframes)",
    )
    kmeans_n_init: int = Field(3, ge=1, description="k-means++ restarts per K")
    selection_sample: int = Field(
        4000, ge=10,
        description="K is chosen on a seeded random sample of at most this many keyframes; "
                    "the chosen K is then fitted on all of them",
    )
    minibatch_above: int = Field(
        10000, ge=1, description="the final fit uses MiniBatchKMeans above this many keyframes"
    )
    max_gap: int = Field(
        1, ge=0,
        description="keyframes of other clusters allowed between two consecutive keyframes of "
                    "one sequence (0: strictly consecutive)",
    )
    min_length: int = Field(1, ge=1, description="sequences shorter than this (keyframes) are dropped")
    max_sequence_s: Optional[float] = Field(
        2.0, gt=0,
        description="a finer scale of sequences: runs spanning more than this (s) are also cut into the fewest "
                    "equal-time parts no longer than it (but of at least 5 keyframes), linked among themselves in a second sequence graph "
                    "(its own t_s); the frame pairs only it reaches join the whole runs' candidates, marked "
                    "why.finer and verified after all of them (slam.frontend.loops.hierarchical._sequence_scales). "
                    "A long run's SeqVLAD blurs its places: on the rendered apartment walks (1 of 7 clusters one "
                    "17 s run) the noisy-odometry experiment's hierarchical APE went 0.176 -> 0.162 and 0.159 -> "
                    "0.145 m with 2 s (benchmarks/README.md, session 26); none = the whole runs alone (the paper)",
    )
    sequence_descriptor: Literal["seqvlad", "mean", "fixed"] = Field(
        "seqvlad",
        description="'seqvlad': one VLAD over all local features of the sequence; 'mean': mean "
                    "of the frame global descriptors; 'fixed': sequences cut into chunks of "
                    "fixed_length keyframes (the paper's ablation), each a SeqVLAD",
    )
    fixed_length: int = Field(5, ge=1, description="chunk length (keyframes) of 'fixed'")
    pca_dim: Optional[int] = Field(
        None, ge=1, description="PCA (seeded) of the sequence descriptors to this many dims; none = off"
    )
    sequence_threshold: float = Field(
        -1.0, ge=-1, le=1,
        description="t_s: sequences are linked at this descriptor cosine or more (the default -1 leaves it "
                    "to sequence_percentile). Calibrated for VLAD (64 words, intra + power normalised) on the synthetic office (seed 0, ground-truth poses): true loops have a VLAD cosine of ~0.06 (median) against ~0.03 for the 90th percentile of non-loops, so absolute cosines are small; "
                    "t_s 0.1 / t_g 0.03 gave the best AP there (0.2 / 0.03 is stricter). Other "
                    "descriptors (cnn-gem: ~0.9 for everything) need their own, or the percentile options",
    )
    frame_threshold: float = Field(
        -1.0, ge=-1, le=1,
        description="t_g: inside linked sequences, frame pairs at this global-descriptor cosine "
                    "or more become candidates (see sequence_threshold)",
    )
    sequence_percentile: Optional[float] = Field(
        80.0, ge=0, le=100,
        description="if set, t_s = max(sequence_threshold, this percentile of the cosines of "
                    "temporally separated sequence pairs). Relative thresholds carry across "
                    "descriptors and data: 80/80 gave the best AP of the settings tried on "
                    "tum_fr1_rpy (0.075 vs 0.015 for absolute 0.1/0.03), tum_fr3_cabinet (0.022 vs "
                    "0) and the synthetic office (0.415 vs 0.398)",
    )
    frame_percentile: Optional[float] = Field(
        80.0, ge=0, le=100,
        description="if set, t_g = max(frame_threshold, this percentile of the cosines of a "
                    "seeded sample of temporally separated keyframe pairs)",
    )
    temporal_window_s: float = Field(
        10.0, ge=0, description="pairs (and sequences) closer in time than this are not loops (s)"
    )
    max_pairs_per_link: Optional[int] = Field(
        None, ge=1,
        description="keep only the best n frame pairs of each linked sequence pair; none = all (the paper)",
    )
    max_links_per_sequence: Optional[int] = Field(
        10, ge=1,
        description="keep a sequence-graph edge only if it is among the n most similar of one of "
                    "its sequences; bounds the graph to O(sequences) edges when a percentile "
                    "threshold would link a fixed fraction of all pairs (at 20k synthetic keyframes: "
                    "164823 links, 8.1M candidates, 71 s, 6 GB without it); none = every edge (the paper). "
                    "On the real and rendered runs here no sequence had 10 links, so it changed nothing there",
    )

    @field_validator("k_selection")
    @classmethod
    def _fixed_k_positive(cls, value):
        if isinstance(value, int) and value < 1:
            raise ValueError("a fixed k_selection must be at least 1")
        return value

    @field_validator("k_max")
    @classmethod
    def _k_range(cls, value: int, info):
        k_min = info.data.get("k_min")
        if k_min is not None and value < k_min:
            raise ValueError(f"k_max ({value}) is smaller than k_min ({k_min})")
        return value


class RetrievalConfig(_Closed):
    """Brute-force retrieval: every keyframe against all earlier ones outside the temporal
    window, top-k by global-descriptor cosine (``slam.frontend.loops.retrieval``)."""

    top_k: int = Field(
        5, ge=1,
        description="candidates per query keyframe (1 is the classic place-recognition top-1; 5 "
                    "gave this baseline its best AP on the synthetic office, so the comparison is fair)",
    )
    similarity_threshold: float = Field(
        0.05, ge=-1, le=1, description="a top-k match needs at least this cosine. Calibrated for VLAD (64 words, intra + power normalised) on the synthetic office (seed 0, ground-truth poses): true loops have a VLAD cosine of ~0.06 (median) against ~0.03 for the 90th percentile of non-loops, so absolute cosines are small"
    )
    temporal_window_s: float = Field(10.0, ge=0, description="earlier keyframes closer than this are skipped (s)")
    block_size: int = Field(1024, ge=1, description="query keyframes per block of the similarity product")


class BowLoopConfig(_Closed):
    """DBoW2-style bag of words (``slam.frontend.loops.bow``); defaults are DLoopDetector's."""

    alpha: float = Field(
        0.3, gt=0,
        description="threshold on the normalised score eta = s(v_t, v_j) / s(v_t, v_t-1)",
    )
    min_normaliser: float = Field(
        0.005, ge=0,
        description="queries whose score against the previous keyframe is below this are "
                    "skipped (DLoopDetector's min_nss_factor)",
    )
    top_k: int = Field(1, ge=1, description="candidates (islands, if grouped) per query keyframe")
    temporal_window_s: float = Field(10.0, ge=0, description="earlier keyframes closer than this are skipped (s)")
    island_gap: Optional[int] = Field(
        3, ge=0,
        description="group matches whose keyframes are at most this many keyframes apart into "
                    "islands (DLoopDetector's max_intragroup_gap); none = no islands",
    )


class LoopsConfig(_Closed):
    """Which loop-closure detector runs, and the config of each (``slam.frontend.loops``)."""

    mode: str = Field(
        "hierarchical",
        description="a name of slam.frontend.loops.LOOP_MODES: the detector `slam-app process` runs "
                    "(candidates are verified and tested for consistency before they become pose-graph "
                    "edges); 'none' = tracking only",
    )
    hierarchical: HierarchicalConfig = HierarchicalConfig()
    retrieval: RetrievalConfig = RetrievalConfig()
    bow: BowLoopConfig = BowLoopConfig()
    inject_false_fraction: float = Field(
        0.0, ge=0, le=1,
        description="robustness experiment: add this fraction (of the verified candidates) of random "
                    "keyframe pairs, seeded, marked 'injected' in loops.csv; verification must reject "
                    "them or the pose graph prune them. 0 in normal use",
    )
    inject_seed: int = Field(0, description="seed of the injected pairs")

    @field_validator("mode")
    @classmethod
    def _known_mode(cls, value: str) -> str:
        # Imported here: the registry imports this module, and config loading must not pull
        # the detectors in before they are needed.
        from slam.frontend.loops import LOOP_MODES

        if value not in LOOP_MODES:
            raise ValueError(f"unknown loop mode {value!r}; known modes: {', '.join(LOOP_MODES)}")
        return value


class DescriptorConfig(_Closed):
    """How keyframes are described for loop detection (``slam.frontend.descriptors``).

    Local RootSIFT features, a VLAD vocabulary and a BoW vocabulary are always built (the loop
    detectors use them whatever ``method`` is); ``method`` picks what the global descriptors are.
    """

    method: Literal["vlad", "cnn-gem", "bow"] = Field(
        "vlad",
        description="global descriptor: VLAD of RootSIFT, GeM-pooled CNN features (needs "
                    "cnn_weights) or L2-normalised BoW tf-idf",
    )
    max_features: int = Field(1000, ge=1, description="RootSIFT features per keyframe (the strongest)")
    vocabulary_size: int = Field(64, ge=2, description="VLAD visual words (VLAD dim = 128 * this)")
    bow_vocabulary_size: int = Field(
        1000, ge=2, description="BoW visual words (a flat k-means vocabulary; DBoW2 uses a tree)"
    )
    vocabulary_samples: int = Field(
        50000, ge=100,
        description="RootSIFT descriptors sampled from the run's keyframes to fit each vocabulary",
    )
    vocabulary_iterations: int = Field(
        100, ge=1, description="most Lloyd iterations of the VLAD vocabulary's k-means (it stops earlier once converged)"
    )
    vocabulary_file: Optional[Path] = Field(
        None,
        description="an .npz from slam.frontend.descriptors.save_vocabulary_file: vocabularies "
                    "loaded instead of fitted on the run's keyframes; none = fit them",
    )
    intra_normalise: bool = Field(True, description="VLAD: L2-normalise each word's residual sum")
    power_normalise: bool = Field(True, description="VLAD: signed square root before the final L2")
    pca_dim: Optional[int] = Field(
        None, ge=1,
        description="PCA-whiten the global descriptors to this many dims, fitted on the run's "
                    "keyframes (at most keyframes - 1); none = off",
    )
    seed: int = Field(0, description="seeds the vocabulary sampling and k-means (and torch, for cnn-gem)")
    cnn_backbone: Literal["mobilenet_v2", "resnet50", "resnet101"] = Field(
        "mobilenet_v2", description="cnn-gem: backbone, in torchvision's state-dict layout"
    )
    cnn_weights: Optional[Path] = Field(
        None, description="cnn-gem: local file of the backbone's ImageNet weights (required)"
    )
    cnn_image_size: int = Field(320, ge=32, description="cnn-gem: images resized to this short side (px)")
    gem_p: float = Field(3.0, gt=0, description="cnn-gem: generalised-mean pooling exponent (1 = average)")


class VerifyConfig(_Closed):
    """Loop-candidate verification: ASIFT matches -> PnP RANSAC on depth -> coloured ICP, and the
    gates an edge must pass (:mod:`slam.frontend.verify`)."""

    seed: int = Field(0, description="seeds the PnP RANSAC")
    budget_s: float = Field(
        10.0, ge=0,
        description="seconds of verification per loop mode at least (each pair charged what it cost when "
                    "verified, features included: with several `workers`, its thread's time / workers, its "
                    "share of the wall clock); the budget is the larger of this and budget_fraction of "
                    "the tracking stage's time, so that it grows with the recording and stays a minor part of "
                    "a run. Candidates are verified in `order` until it is spent, the rest are listed in "
                    "loops.csv as not verified and the log says so. 0 = no time limit. Where the budget binds, "
                    "how many are verified depends on the machine's speed: for runs that must repeat exactly on "
                    "any machine, set 0 and cap by max_candidates",
    )
    budget_fraction: float = Field(
        0.25, ge=0,
        description="the budget per mode as a fraction of the tracking stage's seconds, where that is more "
                    "than budget_s (0: budget_s alone)",
    )
    max_candidates: int = Field(
        0, ge=0, description="verify at most this many candidates (0 = no count limit, only budget_s)"
    )
    workers: int = Field(
        2, ge=1, le=64,
        description="threads verifying candidates at once, each with one OpenCV and one BLAS thread (most of "
                    "the work is OpenCV's ASIFT and BLAS matching, which run beside each other; Open3D's ICP "
                    "takes turns). Every pair's result is the same on any count; the budget charges each pair "
                    "its share of the wall clock (its thread's seconds / workers), so the same budget verifies "
                    "more candidates: 120 of the demo's in 8.1 s on 2 threads against 11.9 s on 1. 1: one "
                    "after another in the calling thread",
    )
    suppression_radius: int = Field(
        0, ge=0,
        description="while choosing the max_candidates to verify, skip a candidate whose two keyframes "
                    "are both within this many keyframes of an already chosen pair (0 = best by score)",
    )
    order: Literal["score", "per_link"] = Field(
        "per_link",
        description="which candidates use the budget first: the best by score, or (per_link) "
                    "the best pair of every hierarchical sequence-graph link first, then the rest by score "
                    "(other modes have no links: score order)",
    )
    link_prior: bool = Field(
        True,
        description="hierarchical mode: once a pair of a sequence-graph link is verified, the link's other "
                    "pairs start the dense ICP from its pose carried along the tracked poses (no features, "
                    "no PnP; every geometric gate still applies; an edge seeds its link only if it agrees with "
                    "the odometry). A link is one place seen twice, so one verified pair gives the others "
                    "their pose: a pair from a prior costs about a third of one from features, and on the "
                    "rendered office walks hierarchical verified 1.8-2.5x as many edges in the same budget "
                    "(benchmarks/README.md, session 18). false: every pair from its own features",
    )
    link_prior_rmse_ratio: float = Field(
        2.0, gt=0,
        description="link priors: a pair verified from a prior's carried pose must fit as tightly as the pair "
                    "verified from features at the root of the prior's chain did: ICP RMSE at most this times "
                    "that pair's + link_prior_rmse_slack_m, else it is rejected. On the demo's frames the "
                    "derived edges 10-24 cm off had RMSEs of 6.1-11.6 mm against 0.7-1.5 mm for their seeds",
    )
    link_prior_rmse_slack_m: float = Field(
        0.001, ge=0, description="link priors: what a pair from a prior may fit looser than link_prior_rmse_ratio "
                                 "times its root's RMSE (m): the depth noise a tight root's RMSE leaves out",
    )
    link_prior_retry_fit: bool = Field(
        True,
        description="link priors: a pair whose ICP from the carried pose converged but failed the fit gate "
                    "(link_prior_rmse_ratio) is verified again from its own features, both attempts charged to "
                    "the budget; pairs whose prior finds no overlap are not retried (most do not overlap). "
                    "Measured in benchmarks/README.md, session 23",
    )
    link_prior_max_root_rmse_m: Optional[float] = Field(
        0.004, gt=0,
        description="link priors: a pair verified from its features seeds its link only if its ICP RMSE is at most "
                    "this (m); none: any that agrees with the odometry. A loose root lets its derived pairs fit "
                    "loosely too (link_prior_rmse_ratio is relative to it), and a wrong root's pose is copied "
                    "into every pair of its link: on the rendered office with an unregistered Kinect one root "
                    "31 cm off (RMSE 9.8 mm) gave 24 derived edges 22-32 cm off, and hierarchical ended worse "
                    "than no loop closure (benchmarks/README.md, session 20)",
    )
    feature: Literal["asift", "rootsift", "sift"] = Field(
        "rootsift", description="local features matched first (rootsift at scale 1: the description stage's own)"
    )
    feature_scale: float = Field(1.0, gt=0, le=1, description="detect on the keyframe image scaled by this")
    max_features: int = Field(1000, ge=0, description="strongest features kept per keyframe (0: all)")
    fallback: Literal["asift", "none"] = Field(
        "asift", description="where the first features give too few matches or PnP inliers (a wide "
                             "baseline), match affine-invariant ones (ASIFT) instead; none: reject"
    )
    fallback_scale: float = Field(
        1.0, gt=0, le=1,
        description="ASIFT on the keyframe image scaled by this (0.5 lost every wide-baseline edge of the "
                    "rendered office at 320x240)",
    )
    fallback_max_features: int = Field(
        3000, ge=0, description="ASIFT features kept per keyframe, the strongest spread over an 8x8 grid (0: all)"
    )
    fallback_max_tilt: int = Field(
        2, ge=1, le=6,
        description="ASIFT's simulated tilts up to sqrt(2)^this: 2 = up to 60 deg off the surface normal "
                    "(measured on rendered office revisits: as many matches as the paper's 5, at 35 % of the time)",
    )
    fallback_rotate_step: float = Field(90.0, gt=0, le=180, description="ASIFT's in-plane rotation step (deg) / tilt")
    ratio_test: float = Field(0.8, gt=0, le=1, description="Lowe's ratio, applied both ways (mutual)")
    pnp_reprojection_px: float = Field(3.0, gt=0, description="RANSAC inlier threshold at keyframe scale")
    min_inliers: int = Field(
        12, ge=6,
        description="PnP inliers needed (25 until session 16: a place seen from the far side shares 10-21 ASIFT "
                    "inliers, and where PnP finds them the pose is right; the wrong poses such few matches "
                    "also give are refused by the free-space test)",
    )
    min_inlier_ratio: float = Field(0.15, ge=0, le=1, description="PnP inliers / matches with depth needed")
    depth_max: float = Field(4.0, gt=0, description="depth used by the dense ICP (m)")
    icp_max_distance: float = Field(0.02, gt=0, description="ICP correspondence distance (m)")
    icp_iterations: list[int] = Field(
        [6, 3], min_length=1,
        description="dense (projective) ICP iterations per image pyramid level, coarsest first",
    )
    refine_iterations: list[int] = Field(
        [],
        description="iterations per level of the depth-only ICP (refine, cross-check), coarsest first; empty: "
                    "icp_iterations. Measured (session 16) with [3], the finest level alone from the hybrid result: "
                    "26 -> 15 ms a call and the rendered apartment's edges closer to the ground truth (200 "
                    "candidates: 195 -> 199 edges, 90th percentile 2.0 mm / 0.08 deg -> 1.3 mm / 0.04 deg), but on "
                    "tum_fr1_rpy, every candidate verified, ATE retrieval / bow / hierarchical 0.0280 / 0.0261 / "
                    "0.0271 -> 0.0283 / 0.0256 / 0.0294 m, so it is not the default",
    )
    min_fitness: float = Field(
        0.12, ge=0, le=1,
        description="ICP fitness needed: the fraction of the keyframe's depth pixels with a correspondence "
                    "(projective: ~0.8x the nearest-neighbour fraction of point-cloud ICP, measured on tum_fr1_rpy). "
                    "0.2 until session 16: ICP started from the ground-truth pose of rendered revisits at 90-180 deg "
                    "reaches a median 0.18 (their overlap, not their error), so overlap is judged by "
                    "max_free_space_violation instead",
    )
    max_rmse: float = Field(0.03, gt=0, description="ICP inlier RMSE allowed (m)")
    max_free_space_violation: float = Field(
        0.25, ge=0, le=1,
        description="largest share of the registered overlap that may contradict the other keyframe's view: "
                    "j's depth moved into i's camera lying more than free_space_margin in front of the nearest "
                    "surface i sees (slam.frontend.verify.free_space_violation); 1 = no such test. Measured "
                    "(session 16, candidates verified with 12 inliers and no fitness gate): correct poses "
                    "(< 10 cm / 5 deg off) at most 0.12 (99 % below 0.03) on the rendered office and apartment "
                    "walks, 0.17 on tum_fr1_rpy (real depth); wrong ones 0.28-0.98 on the rendered walks, but 0 "
                    "where the apartment's twin rooms are identical (that is the consistency test's job)",
    )
    free_space_margin: float = Field(
        0.03, gt=0, description="how far in front of i's surface a point of j must lie to violate it (m)"
    )
    max_icp_shift: float = Field(0.15, gt=0, description="ICP may move the PnP pose this far (m)")
    max_icp_turn: float = Field(8.0, gt=0, description="... and turn it this much (deg)")
    min_conditioning: float = Field(
        1e-3, ge=0, description="smallest / largest eigenvalue of the information matrix: below it, "
                                "the registration is degenerate (e.g. a single wall) and refused"
    )
    edge_sigma_m: float = Field(
        0.01, gt=0,
        description="a loop edge is never trusted beyond this translation accuracy (m): its information "
                    "keeps the shape of the ICP correspondences' but is scaled to this standard deviation "
                    "in its best direction, or to the disagreement of the cross-check, if larger",
    )
    edge_sigma_deg: float = Field(0.5, gt=0, description="... nor beyond this rotation accuracy (deg)")
    refine: Literal["depth", "coloured"] = Field(
        "depth",
        description="the edge's final relative pose: 'depth' = point-to-plane ICP on depth alone, started "
                    "from the coloured ICP result (measures the depth geometry, as the odometry does); "
                    "'coloured' = the coloured ICP result. Measured on tum_fr1_rpy against the ground "
                    "truth at the depth time: depth-only 1.10 deg, coloured 1.95 deg (median, 44 pairs)",
    )
    min_plane_conditioning: float = Field(
        0.02, ge=0, le=1,
        description="refine: depth is used only where the surfaces' normals pin the translation: smallest / "
                    "largest eigenvalue of sum(n n^T) over the ICP correspondences at least this, else the "
                    "coloured result stands (point-to-plane slides along walls and corridors). Measured: the "
                    "rendered office's wall views 0.0008-0.0022 (depth-only slid 1-24 cm, coloured 1-3 mm off), "
                    "tum_fr1_rpy's desk 0.036-0.31",
    )
    max_cross_check_m: float = Field(
        0.08, gt=0,
        description="an edge whose coloured and depth-only refinements disagree by more than this (m) is "
                    "rejected: trusted no better than that, it could not be told from a wrong loop "
                    "(loop_eval.edge_max_error_m is 0.10)",
    )
    max_cross_check_deg: float = Field(4.0, gt=0, description="... or by more than this (deg)")
    cross_check: bool = Field(
        True,
        description="widen each edge's covariance to the gap between the coloured and the depth-only "
                    "refinement (colour misregistered from depth, a weak overlap): two refinements that "
                    "disagree by that much measure the pose no better",
    )


class NoisyOdometryConfig(_Closed):
    """`slam-app experiment noisy-odometry`: ground-truth keyframe odometry with Gaussian noise
    added to every step (translation per axis, rotation as a rotation vector per axis)."""

    translation_mean: float = Field(0.0, description="mean of the translation noise per step and axis (m)")
    translation_sigma: float = Field(0.02, ge=0, description="its standard deviation (m)")
    rotation_mean_deg: float = Field(0.0, description="mean of the rotation noise per step and axis (deg)")
    rotation_sigma_deg: float = Field(1.0, ge=0, description="its standard deviation (deg)")
    seeds: int = Field(5, ge=1, description="noise draws (seeds first_seed .. first_seed+seeds-1); the table averages over them")
    first_seed: int = Field(0, ge=0, description="the first noise seed (`slam-app batch` runs one seed per task)")
    information: Literal["noise", "depth"] = Field(
        "noise",
        description="information of the noisy odometry edges: 'noise' = the inverse of the injected "
                    "covariance (the backend knows how noisy its odometry is), 'depth' = what the tracker "
                    "would report from the depth images (it trusts the odometry as a real run does)",
    )
    verify_all: bool = Field(
        True,
        description="verify every candidate of each mode (verify.budget_s = 0; verify.max_candidates still "
                    "caps), as the paper's experiment compares the modes' loop sets; false: the verification "
                    "budget of a SLAM run (here its 10 s floor, the experiment has no tracking time). Measured "
                    "on the rendered office and apartment walks (benchmarks/README.md, session 17): within the "
                    "budget the modes end level, with every candidate hierarchical is below both baselines on all four",
    )


class ExperimentConfig(_Closed):
    """Settings of the experiments (`slam-app experiment ...`)."""

    noisy_odometry: NoisyOdometryConfig = NoisyOdometryConfig()


class SlamConfig(_Closed):
    """The root config of a run."""

    seed: int = Field(0, description="seeds numpy, OpenCV, torch and open3d for repeatable runs")
    deterministic: bool = Field(
        True,
        description="run Open3D on one thread: its parallel reductions otherwise make two runs "
        "differ by millimetres (measured: 3.5 mm over 60 frames of tum_fr1_rpy)",
    )
    dataset: DatasetConfig = DatasetConfig()
    tracking: TrackingConfig = TrackingConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    mapping: MappingConfig = MappingConfig()
    verify: VerifyConfig = VerifyConfig()
    descriptors: DescriptorConfig = DescriptorConfig()
    loops: LoopsConfig = LoopsConfig()
    loop_eval: LoopEvalConfig = LoopEvalConfig()
    experiment: ExperimentConfig = ExperimentConfig()


def load_config(path: Path | None = None, overrides: list[str] | None = None) -> SlamConfig:
    """Load a YAML config (or the defaults) and apply ``key.sub=value`` overrides.

    Raises ConfigError naming the bad key or value.
    """
    data: dict[str, Any] = {}
    if path is not None:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {path} is not valid YAML: {exc}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a mapping at the top level")
    for item in overrides or []:
        _apply_override(data, item)
    try:
        return SlamConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, path)) from None


def dump_config(config: SlamConfig) -> str:
    """The config as YAML text (loadable by :func:`load_config`)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def _apply_override(data: dict[str, Any], item: str) -> None:
    if "=" not in item:
        raise ConfigError(f"--set expects key=value (e.g. dataset.stride=2), got {item!r}")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {item!r} has an empty key")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {item!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = yaml.safe_load(raw) if raw.strip() else None


def _format_validation_error(exc: ValidationError, path: Path | None) -> str:
    where = f" in {path}" if path else ""
    problems = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        if err["type"] == "extra_forbidden":
            problems.append(f"unknown key {loc!r} (see `slam-app config` for the valid keys)")
        else:
            problems.append(f"{loc}: {err['msg']}")
    return f"invalid config{where}: " + "; ".join(problems)
