"""Depth-to-colour registration: depth images taken by a separate depth camera, re-projected
into the colour camera, as a Kinect driver's "registered depth" mode does.

Every later stage pairs a colour pixel with the depth at the same pixel (the motion guess, the
verifier's PnP, coloured ICP, the TSDF's colours). With an unregistered RGB-D stream (raw Kinect
v1 IR and colour cameras: 2.5 cm apart, slightly rotated, other focal lengths) that pairing is
wrong by a few pixels, more at depth edges. Given the depth camera's intrinsics and its pose in
the colour camera (``intrinsics.json``, key ``depth_camera``), each valid depth pixel is
back-projected, moved into the colour camera and projected with the colour intrinsics; where
several land on one pixel the nearest wins (a z-buffer), and pixels nothing lands on stay 0
(invalid), as in a driver's registered image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam.errors import DatasetError
from slam.types import Intrinsics

EXPECTED = (
    '"depth_camera": {"width": 640, "height": 480, "fx": 570.3, "fy": 570.3, "cx": 320, "cy": 240, '
    '"T_color_depth": [[1, 0, 0, -0.025], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]} '
    "(or Open3D's column-major \"intrinsic_matrix\" instead of fx fy cx cy; T_color_depth: the depth "
    "camera's pose in the colour camera's frame, metres, row-major)"
)


class DepthRegistration:
    """Forward z-buffered reprojection of depth into the colour camera: every valid depth pixel
    is back-projected with the depth camera's intrinsics, moved by ``T_color_depth`` (x_color =
    T @ x_depth), projected into the colour camera and rounded to the nearest pixel; where several
    land on one pixel the nearest wins, pixels nothing lands on are holes (0). The reader uses it
    on load; the renderer (slam.synth) uses it as a driver's registration, holes kept."""

    def __init__(self, depth: Intrinsics, colour: Intrinsics, T_color_depth: np.ndarray) -> None:
        self.depth, self.colour = depth, colour
        self.T_color_depth = np.asarray(T_color_depth, dtype=np.float64)
        T = self.T_color_depth
        v, u = np.mgrid[0 : depth.height, 0 : depth.width]
        rays = np.stack([(u - depth.cx) / depth.fx, (v - depth.cy) / depth.fy, np.ones(u.shape)], -1).reshape(-1, 3)
        # p_colour = z * (R @ ray) + t: the rotated rays are the same for every frame
        self._rays = (rays @ T[:3, :3].T).astype(np.float32)
        self._t = T[:3, 3].astype(np.float32)

    def apply(self, depth: np.ndarray, fill: bool = True) -> np.ndarray:
        """(H_d, W_d) float32 metres in the depth camera -> (H_c, W_c) float32 metres in the
        colour camera, 0 where no depth lands (``fill``: one-pixel gaps filled, :func:`fill_pinholes`)."""
        if depth.shape != (self.depth.height, self.depth.width):
            raise DatasetError(
                f"depth image is {depth.shape[1]}x{depth.shape[0]} but intrinsics.json's depth_camera "
                f"is {self.depth.width}x{self.depth.height}"
            )
        k = self.colour
        z = depth.reshape(-1)
        valid = np.flatnonzero(z > 0)
        p = z[valid, None] * self._rays[valid] + self._t
        p = p[p[:, 2] > 1e-3]
        u = np.rint(k.fx * p[:, 0] / p[:, 2] + k.cx)
        v = np.rint(k.fy * p[:, 1] / p[:, 2] + k.cy)
        inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        index = v[inside].astype(np.int64) * k.width + u[inside].astype(np.int64)
        out = np.full(k.width * k.height, np.inf, np.float32)
        np.minimum.at(out, index, p[inside, 2])  # z-buffer: the nearest point per pixel (ufunc.at applies all)
        out[np.isinf(out)] = 0.0
        out = out.reshape(k.height, k.width)
        return fill_pinholes(out) if fill else out


def fill_pinholes(depth: np.ndarray, tolerance: float = 0.03) -> np.ndarray:
    """Fill the one-pixel gaps a forward projection leaves where the colour camera samples
    finer than the depth camera (a larger focal length, a tilt): an empty pixel whose two
    horizontal (else vertical) neighbours hold depths within ``tolerance`` of each other (relative)
    gets the nearer of the two. A gap across a depth edge stays empty."""
    out = depth.copy()
    for axis in (1, 0):
        a = np.roll(out, 1, axis=axis)
        b = np.roll(out, -1, axis=axis)
        fill = (out == 0) & (a > 0) & (b > 0) & (np.abs(a - b) <= tolerance * np.minimum(a, b))
        # np.roll wraps around: the border row / column has no neighbour on one side
        if axis == 1:
            fill[:, 0] = fill[:, -1] = False
        else:
            fill[0, :] = fill[-1, :] = False
        out[fill] = np.minimum(a, b)[fill]
    return out


def depth_registration(value: object, color: Intrinsics, path: Path) -> DepthRegistration | None:
    """The ``depth_camera`` entry of ``intrinsics.json`` (``path``, for the message), or None when
    absent. Raises DatasetError saying what is expected on anything malformed."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise DatasetError(f"{path}: 'depth_camera' must be an object: {EXPECTED}")
    try:
        if "intrinsic_matrix" in value:
            if len(value["intrinsic_matrix"]) != 9:
                raise ValueError("intrinsic_matrix needs 9 numbers")
            depth = Intrinsics.from_open3d_json(value)
        else:
            depth = Intrinsics(width=int(value["width"]), height=int(value["height"]), fx=float(value["fx"]),
                               fy=float(value["fy"]), cx=float(value["cx"]), cy=float(value["cy"]))
        T = np.asarray(value["T_color_depth"], dtype=np.float64)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DatasetError(f"{path}: bad 'depth_camera' ({exc}); expected {EXPECTED}") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise DatasetError(f"{path}: 'depth_camera'.'T_color_depth' must be a finite 4x4 rigid transform; "
                           f"expected {EXPECTED}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise DatasetError(f"{path}: 'depth_camera'.'T_color_depth' has no rotation in its upper-left 3x3 "
                           f"(R R^T must be I, det R = 1)")
    if min(depth.fx, depth.fy) <= 0 or min(depth.width, depth.height) <= 0:
        raise DatasetError(f"{path}: 'depth_camera' focal lengths and image size must be positive")
    return DepthRegistration(depth, color, T)
