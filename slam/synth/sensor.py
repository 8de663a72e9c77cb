"""What a real RGB-D sensor does to the data: named presets of systematic defects.

A :class:`SensorModel` describes a colour camera and a depth camera that are *not* the same
camera, as on a Kinect v1, and the defects this brings:

- **misregistration**: the depth camera sits at ``T_color_depth`` (its pose in the colour
  camera's frame: ``p_color = T_color_depth @ p_depth``; a few cm baseline along x and a
  fraction of a degree of rotation) and has its own intrinsics (focal length scaled by
  ``depth_focal_scale``, principal point moved by ``depth_principal_offset_px``). Unregistered
  data keeps the depth camera's pixels; *registered* data is what a driver's factory
  registration makes of them: every depth pixel reprojected into the colour camera
  (z-buffered, holes where nothing lands) with a slightly wrong extrinsic
  (:meth:`SensorModel.registration_extrinsic`), as on real hardware;
- **time offset**: depth is sampled ``depth_time_offset_s`` after the colour frame's stamp;
- **depth bias**: ``z_measured = depth_scale * z * (1 + depth_bias_per_m * z)``, applied before
  the random Kinect noise (:class:`slam.synth.noise.KinectNoise`);
- **rolling shutter** (optional): each image row is exposed at
  ``t + (row / (H - 1) - 0.5) * rolling_shutter_s`` (the stamp is the centre row's time), for
  both cameras.

Conventions of every preset (written to ``synth.json`` too): the ground truth is the colour
camera's pose ``T_world_color`` at the colour stamp; the intrinsics a reader gets are the
colour camera's. So for unregistered presets the depth pixels do *not* follow the intrinsics
and pose the dataset claims, exactly as when raw Kinect streams are read as one camera.

The presets are in :data:`SENSORS`; ``ideal`` is a single perfect camera (the renderer's
original behaviour, bit for bit). This module needs only numpy and scipy; rendering with a
model is :class:`slam.synth.render.SensorRenderer`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy.spatial.transform import Rotation

from slam.errors import SlamError
from slam.types import Intrinsics

Vec3 = tuple[float, float, float]


def rigid(position_m: Vec3, rotation_deg: Vec3) -> np.ndarray:
    """4x4 float64 rigid transform from a translation (metres) and a rotation vector (axis times
    angle, degrees)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(np.asarray(rotation_deg, dtype=np.float64))).as_matrix()
    T[:3, 3] = position_m
    return T


@dataclass(frozen=True)
class SensorModel:
    """Systematic defects of an RGB-D sensor (see the module docstring); neutral by default.

    Lengths in metres, angles in degrees, times in seconds, pixel offsets at 640 px image width
    (scaled with the width).
    """

    name: str
    description: str = ""
    depth_position_m: Vec3 = (0.0, 0.0, 0.0)
    """Depth camera centre in the colour camera frame (x right, y down, z forward)."""
    depth_rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    """Rotation vector of R_color_depth (depth camera axes in the colour camera frame)."""
    depth_focal_scale: float = 1.0
    """Depth camera fx, fy = the colour camera's times this."""
    depth_principal_offset_px: tuple[float, float] = (0.0, 0.0)
    """Depth camera (cx, cy) = the colour camera's plus this, at 640 px width."""
    registered: bool = False
    """True: depth is reprojected into the colour camera (a driver's registration)."""
    registration_position_error_m: Vec3 = (0.0, 0.0, 0.0)
    registration_rotation_error_deg: Vec3 = (0.0, 0.0, 0.0)
    """Miscalibration of the extrinsic the registration uses (see :meth:`registration_extrinsic`)."""
    depth_time_offset_s: float = 0.0
    """Depth is sampled at the colour stamp plus this."""
    depth_scale: float = 1.0
    depth_bias_per_m: float = 0.0
    """Range-growing bias: z_measured = depth_scale * z * (1 + depth_bias_per_m * z)."""
    rolling_shutter_s: float = 0.0
    """Readout time from the top to the bottom row (0: global shutter), both cameras."""
    calibrated: bool = False
    """Unregistered depth whose depth camera is written into intrinsics.json (``depth_camera``,
    the intrinsics and the registration extrinsic, errors included), so the reader registers it."""

    def __post_init__(self) -> None:
        if self.depth_focal_scale <= 0 or self.depth_scale <= 0:
            raise ValueError(f"sensor {self.name!r}: depth_focal_scale and depth_scale must be positive")
        if self.rolling_shutter_s < 0:
            raise ValueError(f"sensor {self.name!r}: rolling_shutter_s must be >= 0")
        if not (self.registered or self.calibrated) and (any(self.registration_position_error_m)
                                                          or any(self.registration_rotation_error_deg)):
            raise ValueError(f"sensor {self.name!r}: registration errors need registered=True or calibrated=True")
        if self.registered and self.calibrated:
            raise ValueError(f"sensor {self.name!r}: registered depth needs no calibration for the reader")

    @property
    def ideal(self) -> bool:
        """True when every defect is neutral: one perfect camera, rendered by the fast path."""
        neutral = SensorModel(self.name, self.description)
        return all(getattr(self, f.name) == getattr(neutral, f.name) for f in fields(self))

    @property
    def separate_depth_camera(self) -> bool:
        """True when depth must be ray cast on its own (another pose, time or intrinsics)."""
        return (any(self.depth_position_m) or any(self.depth_rotation_deg) or self.depth_focal_scale != 1.0
                or any(self.depth_principal_offset_px) or self.depth_time_offset_s != 0.0)

    def extrinsic(self) -> np.ndarray:
        """True T_color_depth (4x4 float64): the depth camera's pose in the colour camera frame."""
        return rigid(self.depth_position_m, self.depth_rotation_deg)

    def registration_extrinsic(self) -> np.ndarray:
        """The T_color_depth the registration believes: the true one times the error transform
        (expressed in the depth camera frame), ``T_color_depth @ rigid(errors)``."""
        return self.extrinsic() @ rigid(self.registration_position_error_m, self.registration_rotation_error_deg)

    def depth_intrinsics(self, colour: Intrinsics) -> Intrinsics:
        """The depth camera's intrinsics for a colour camera (same image size)."""
        scale = colour.width / 640.0
        dx, dy = self.depth_principal_offset_px
        return Intrinsics(colour.width, colour.height, colour.fx * self.depth_focal_scale,
                          colour.fy * self.depth_focal_scale, colour.cx + dx * scale, colour.cy + dy * scale)

    def bias(self, depth: np.ndarray) -> np.ndarray:
        """Measured depth before random noise (float32 metres, 0 stays 0): the scale and
        range-growing bias applied to clean z-depth."""
        if self.depth_scale == 1.0 and self.depth_bias_per_m == 0.0:
            return depth
        z = depth.astype(np.float32, copy=False)
        return (z * np.float32(self.depth_scale) * (np.float32(1.0) + np.float32(self.depth_bias_per_m) * z)).astype(np.float32)

    def row_time_offsets(self, height: int) -> np.ndarray:
        """(H,) seconds from the frame stamp to each row's exposure (zeros for a global shutter)."""
        if self.rolling_shutter_s == 0.0:
            return np.zeros(height)
        return (np.arange(height) / max(height - 1, 1) - 0.5) * self.rolling_shutter_s

    def to_json(self, colour: Intrinsics) -> dict:
        """Everything ``synth.json`` records: the parameters, the derived cameras, conventions."""
        data = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
        data["T_color_depth"] = self.extrinsic().tolist()
        if self.registered:
            data["T_color_depth_registration"] = self.registration_extrinsic().tolist()
        data["depth_intrinsics"] = self.depth_intrinsics(colour).to_open3d_json()
        data["conventions"] = {
            "ground_truth": "T_world_color: the colour camera's pose at the colour stamp (rgb.txt); the SLAM "
                            "is judged against it",
            "intrinsics": "the intrinsics file is the colour camera's; "
                          + ("depth is registered into the colour camera (with T_color_depth_registration)"
                             if self.registered or not self.separate_depth_camera else
                             "depth pixels are the depth camera's own (depth_intrinsics, pose "
                             "T_world_color(t + depth_time_offset_s) @ T_color_depth), i.e. not registered"),
            "depth_time": "depth sampled at the colour stamp + depth_time_offset_s (poses slerped along the walk, "
                          "held at its ends); the TUM writer keeps one stamp per frame, so depth.txt carries its "
                          "usual fixed 2-12 ms offsets, not this one",
            "depth_bias": "z_measured = depth_scale * z * (1 + depth_bias_per_m * z), before the Kinect noise",
            "rolling_shutter": "row r exposed at t + (r / (H - 1) - 0.5) * rolling_shutter_s (stamp = centre row)",
        }
        return data


_KINECT = SensorModel(
    name="kinect-unregistered",
    description="Kinect v1 streams read as one camera: depth from the IR camera 2.5 cm beside the colour "
                "camera, 15 ms late, with range-growing bias",
    depth_position_m=(-0.025, 0.0, 0.0),  # the IR camera sits 2.5 cm to the colour camera's left
    depth_rotation_deg=(0.3, -0.4, 0.2),  # ~0.54 deg: factory mounting tolerance
    depth_focal_scale=1.02,
    depth_principal_offset_px=(4.0, -3.0),
    depth_time_offset_s=0.015,  # TUM's colour and depth stamps differ by up to ~20 ms
    depth_bias_per_m=0.005,  # 1.5 cm at 2 m, 4.5 cm at 3 m: uncalibrated structured-light depth
)

# A factory calibration's error: 3.7 mm / 0.2 deg (the driver's registration, or the file given to the reader)
_MISCALIBRATION = {"registration_position_error_m": (0.003, -0.001, 0.002),
                   "registration_rotation_error_deg": (0.12, -0.15, 0.05)}

SENSORS: dict[str, SensorModel] = {
    "ideal": SensorModel("ideal", "one perfect camera: depth registered, synchronous and unbiased"),
    "kinect-unregistered": _KINECT,
    "kinect-registered": replace(
        _KINECT, name="kinect-registered",
        description="Kinect v1 with the driver's factory registration (depth reprojected into the colour "
                    "camera with a 3.7 mm / 0.2 deg miscalibrated extrinsic), 15 ms late, biased",
        registered=True, **_MISCALIBRATION,
    ),
}
SENSORS["kinect-unregistered-calibrated"] = replace(
    _KINECT, name="kinect-unregistered-calibrated",
    description="kinect-unregistered with the depth camera's calibration in intrinsics.json (the same 3.7 mm / "
                "0.2 deg miscalibration as kinect-registered's), which the reader registers on load",
    calibrated=True, **_MISCALIBRATION,
)
SENSORS["kinect-registered-rs"] = replace(
    SENSORS["kinect-registered"], name="kinect-registered-rs",
    description="kinect-registered plus a 30 ms rolling-shutter readout on both cameras",
    rolling_shutter_s=0.030,
)
"""Sensor presets by name (``render_dataset(sensor=...)``, ``slam-app synth --sensor``)."""


def get_sensor(sensor: str | SensorModel) -> SensorModel:
    """A preset by name (or a model, returned as is); SlamError listing the names if unknown."""
    if isinstance(sensor, SensorModel):
        return sensor
    try:
        return SENSORS[sensor]
    except KeyError:
        raise SlamError(f"unknown sensor {sensor!r}; choose one of: {', '.join(SENSORS)}") from None
