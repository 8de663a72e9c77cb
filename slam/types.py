"""Plain data types shared by every stage.

Conventions used everywhere in slam-app:
- poses are camera-to-world 4x4 float64 matrices, ``T_world_cam`` (Open3D's "extrinsic" is the
  inverse; convert only at the Open3D call);
- depth is float32 metres, 0 where invalid;
- colour is uint8 RGB (not BGR), HxWx3;
- timestamps are float seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour camera (depth is registered to it), in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def matrix(self) -> np.ndarray:
        """3x3 float64 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (0.5 halves width and height).

        Uses the pixel-centre convention: a pixel centre at u maps to (u + 0.5) * f - 0.5.
        """
        width = int(round(self.width * factor))
        height = int(round(self.height * factor))
        return Intrinsics(
            width=width,
            height=height,
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    def to_open3d_json(self) -> dict:
        """The Open3D ``PinholeCameraIntrinsic`` JSON dict (column-major ``intrinsic_matrix``)."""
        return {
            "width": self.width,
            "height": self.height,
            "intrinsic_matrix": [float(v) for v in self.matrix.T.reshape(-1)],
        }

    @classmethod
    def from_open3d_json(cls, data: dict) -> Intrinsics:
        """Parse the dict written by :meth:`to_open3d_json` (or by Open3D itself)."""
        k = np.asarray(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T
        return cls(
            width=int(data["width"]),
            height=int(data["height"]),
            fx=float(k[0, 0]),
            fy=float(k[1, 1]),
            cx=float(k[0, 2]),
            cy=float(k[1, 2]),
        )


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame of a dataset.

    rgb: HxWx3 uint8 RGB; depth: HxW float32 metres (0 = invalid), registered to rgb;
    timestamp: seconds; index: position in the dataset after stride/first/last selection.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray


@dataclass
class Trajectory:
    """A timed sequence of poses: timestamps (N,) float64 seconds, poses (N, 4, 4) T_world_cam."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(
                f"Trajectory has {len(self.timestamps)} timestamps but {len(self.poses)} poses"
            )

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame, metres."""
        return self.poses[:, :3, 3]


@dataclass(frozen=True)
class Keyframe:
    """A tracked keyframe: what loop detection, verification and fusion need.

    pose: T_world_cam 4x4 float64 (the tracker's estimate); rgb/depth may be downscaled, with
    ``intrinsics`` matching them.
    """

    id: int
    frame_index: int
    timestamp: float
    pose: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    segment: int = 0


@dataclass(frozen=True)
class LoopCandidate:
    """A proposed loop between keyframes i < j, with the detector's score and why it was proposed."""

    i: int
    j: int
    score: float
    why: dict = field(default_factory=dict)


@dataclass(frozen=True)
class LoopEdge:
    """A verified loop: T_ij maps points of keyframe j's camera into keyframe i's camera
    (T_ij = inv(T_world_i) @ T_world_j); information is the 6x6 matrix of the registration."""

    i: int
    j: int
    T_ij: np.ndarray
    information: np.ndarray
    score: float = 0.0
    stats: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Rejection:
    """A loop candidate that failed verification, and the gate it failed."""

    i: int
    j: int
    reason: str
    stats: dict = field(default_factory=dict)
