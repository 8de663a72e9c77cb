"""Typed, nested, closed configuration.

One pydantic model per component under one root, ``extra="forbid"`` at every level (a typo fails
loudly) and frozen (nothing is changed after construction). ``slam-app config`` prints the
defaults as YAML; every run folder gets the resolved config.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from slam.errors import ConfigError


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DatasetConfig(_Closed):
    """How a dataset folder is read."""

    format: str = Field("auto", description="layout name, or 'auto' to guess it from the folder")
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
    max_skipped_fraction: float = Field(
        0.1, ge=0, le=1, description="more unusable frames than this fraction is an error"
    )


class TrackingConfig(_Closed):
    """How frames are tracked and keyframes chosen."""

    scale: float = Field(0.5, gt=0, le=1, description="image scale used for tracking (0.5: 640x480 -> 320x240)")
    method: Literal["point_to_plane", "hybrid"] = Field("point_to_plane", description="dense refinement loss")
    voxel_size: float = Field(0.01, gt=0, description="voxel of the local tracking model (m)")
    block_count: int = Field(10000, gt=0, description="voxel blocks preallocated for the tracking model")
    depth_min: float = Field(0.1, ge=0, description="nearest depth used (m)")
    depth_max: float = Field(4.0, gt=0, description="farthest depth used (m)")
    trunc_voxel_multiplier: float = Field(8.0, gt=0, description="TSDF truncation in voxels")
    odometry_distance: float = Field(0.07, gt=0, description="max point distance for dense correspondences (m)")
    features: int = Field(800, ge=0, description="SIFT features per frame for the motion guess; 0 disables it")
    ratio_test: float = Field(0.8, gt=0, le=1)
    pnp_reprojection_px: float = Field(2.0, gt=0)
    pnp_min_inliers: int = Field(10, ge=6)
    min_fitness: float = Field(0.3, ge=0, le=1, description="dense fitness below this is a failed step")
    max_speed: float = Field(2.0, gt=0, description="plausible camera speed, m/s")
    max_angular_speed: float = Field(360.0, gt=0, description="plausible rotation rate, deg/s")
    max_guess_translation: float = Field(0.10, gt=0, description="dense result may differ from the feature guess by this (m)")
    max_guess_rotation: float = Field(5.0, gt=0, description="... and by this (deg)")
    min_valid_depth: float = Field(0.05, ge=0, le=1, description="frames with less valid depth (fraction of pixels) are not fused")
    max_lost_frames: int = Field(5, ge=0, description="consecutive failed frames before a new segment starts")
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


class MappingConfig(_Closed):
    """How frames are fused into the TSDF map and the mesh extracted."""

    voxel_size: float = Field(0.01, gt=0, description="TSDF voxel edge (m)")
    block_resolution: int = Field(16, ge=4, le=32, description="voxels per block edge")
    block_count: int = Field(
        2000, ge=16,
        description="voxel blocks allocated at the start; the hash map grows when needed "
                    "(each block is block_resolution**3 * 20 bytes, 80 KiB at 16)",
    )
    depth_min: float = Field(0.1, ge=0, description="nearer depth is ignored (m)")
    depth_max: float = Field(3.0, gt=0, description="farther depth is ignored (m)")
    trunc_voxel_multiplier: float = Field(8.0, gt=0, description="TSDF truncation, in voxels")
    weight_threshold: float = Field(
        1.0, gt=0,
        description="a voxel is meshed when its weight (fused frames that saw it) is above this: "
                    "1.0 needs 2 views (drops single-frame outliers), 0.5 meshes single views, "
                    "Open3D's 3.0 needs 4",
    )
    integrate_every: int = Field(1, ge=1, description="fuse() integrates every n-th frame")
    scale: float = Field(1.0, gt=0, le=1, description="image scale used for fusion (0.5: 640x480 -> 320x240)")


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
