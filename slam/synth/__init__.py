"""Procedural indoor RGB-D scenes with exact ground truth, rendered on the CPU.

- :data:`SCENES` / :func:`build_scene`: named scenes (``room``, ``office``, ``apartment``),
  deterministic for a seed; world frame in metres with z up.
- :meth:`Scene.trajectory`: the ground-truth walk, ``T_world_cam`` at 30 Hz.
- :class:`Renderer`: colour, clean depth and Kinect-like noisy depth for any pose.
- :data:`SENSORS` / :class:`SensorModel`: sensor presets (``ideal``, ``kinect-registered``,
  ``kinect-unregistered``, ...): colour-depth misregistration, time offset, depth bias, rolling
  shutter; :class:`SensorRenderer` renders them.
- :func:`render_dataset`: a whole sequence written in a dataset layout (TUM by default).
"""

from slam.synth.noise import KinectNoise
from slam.synth.render import (
    CameraPoses,
    Renderer,
    RenderedView,
    SensorRenderer,
    SynthResult,
    camera_intrinsics,
    frame_rng,
    render_dataset,
)
from slam.synth.scenes import SCENES, Scene, build_scene
from slam.synth.sensor import SENSORS, SensorModel, get_sensor
from slam.io.trajectory import interpolate_poses

# Config overrides for data rendered at 320x240: track and keep keyframes at full resolution,
# i.e. the same images the default config tracks from 640x480 (used by `slam-app demo` and
# benchmarks/compare_modes.py).
SMALL_RENDER_OVERRIDES = ("tracking.scale=1.0", "tracking.keyframe_scale=1.0")

__all__ = [
    "SCENES",
    "SENSORS",
    "SMALL_RENDER_OVERRIDES",
    "CameraPoses",
    "KinectNoise",
    "RenderedView",
    "Renderer",
    "Scene",
    "SensorModel",
    "SensorRenderer",
    "SynthResult",
    "build_scene",
    "camera_intrinsics",
    "frame_rng",
    "get_sensor",
    "interpolate_poses",
    "render_dataset",
]
