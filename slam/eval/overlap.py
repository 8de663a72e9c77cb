"""How much two RGB-D views see of the same surfaces: the basis of ground-truth loop pairs.

A pair of frames (i, j) is a real revisit when a good part of what camera i measured is also in
camera j's picture, unoccluded. :func:`view_overlap` measures exactly that from depth and poses
alone; :func:`view_angle_deg` gives the angle between the two viewing directions, used to bin
loop pairs (same direction ~0 degrees, opposite ~180 degrees).
"""

from __future__ import annotations

import numpy as np

from slam.types import Intrinsics


def view_overlap(
    depth_i: np.ndarray,
    T_world_i: np.ndarray,
    T_world_j: np.ndarray,
    intrinsics: Intrinsics,
    depth_j: np.ndarray | None = None,
    depth_tolerance: float = 0.1,
    stride: int = 4,
) -> float:
    """Fraction of frame i's valid depth pixels that camera j also sees.

    Every ``stride``-th pixel (u, v) of frame i with valid depth (finite, > 0) is back-projected
    to a 3-D point with the pinhole model, ``X_i = z * K^-1 [u, v, 1]``, moved into camera j with
    ``T_j_i = inv(T_world_j) @ T_world_i`` and projected. It counts as seen by j when it lies in
    front of camera j (z_j > 0), projects inside j's image (rounded pixel within 0..W-1,
    0..H-1), and, if ``depth_j`` is given, agrees with j's depth there:
    ``|z_j - depth_j[v_j, u_j]| < depth_tolerance * z_j`` (relative tolerance; a point hidden
    behind something nearer to j, or a hole in depth_j, does not count).

    depth_i, depth_j: HxW float depth in metres (0 or NaN = invalid), the z-depth of a registered
    camera with ``intrinsics`` (no distortion); T_world_i, T_world_j: 4x4 camera-to-world poses
    (OpenCV axes). Without depth_j the result only says whether i's points fall in j's field of
    view, ignoring occlusion. The measure is asymmetric: overlap(i, j) != overlap(j, i) in
    general; take the minimum of both for a strict pair test. Returns 0.0 when frame i has no
    valid depth. Cost: O(H W / stride^2), vectorised.
    """
    depth_i = np.asarray(depth_i)
    h, w = intrinsics.height, intrinsics.width
    if depth_i.shape != (h, w):
        raise ValueError(f"depth_i is {depth_i.shape[::-1]} but the intrinsics are {w}x{h}")
    if depth_j is not None and np.asarray(depth_j).shape != (h, w):
        raise ValueError(f"depth_j is {np.asarray(depth_j).shape[::-1]} but the intrinsics are {w}x{h}")
    stride = max(1, int(stride))
    off = stride // 2
    z = depth_i[off::stride, off::stride].astype(np.float64)
    vs, us = np.mgrid[off:h:stride, off:w:stride]
    valid = np.isfinite(z) & (z > 0)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return 0.0
    z, us, vs = z[valid], us[valid], vs[valid]
    points_i = np.stack([(us - intrinsics.cx) / intrinsics.fx * z, (vs - intrinsics.cy) / intrinsics.fy * z, z], 1)
    T_j_i = np.linalg.inv(np.asarray(T_world_j, dtype=np.float64)) @ np.asarray(T_world_i, dtype=np.float64)
    points_j = points_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    zj = points_j[:, 2]
    front = zj > 1e-6
    safe_z = np.where(front, zj, 1.0)
    uj = np.rint(intrinsics.fx * points_j[:, 0] / safe_z + intrinsics.cx)
    vj = np.rint(intrinsics.fy * points_j[:, 1] / safe_z + intrinsics.cy)
    seen = front & (uj >= 0) & (uj <= w - 1) & (vj >= 0) & (vj <= h - 1)
    if depth_j is not None:
        idx = np.flatnonzero(seen)
        dj = np.asarray(depth_j)[vj[idx].astype(int), uj[idx].astype(int)].astype(np.float64)
        ok = np.isfinite(dj) & (dj > 0) & (np.abs(zj[idx] - dj) < depth_tolerance * zj[idx])
        seen[idx[~ok]] = False
    return float(seen.sum()) / n_valid


def view_angle_deg(T_world_i: np.ndarray, T_world_j: np.ndarray) -> float:
    """Angle in degrees (0..180) between the viewing directions (camera z axes) of two poses."""
    zi = np.asarray(T_world_i, dtype=np.float64)[:3, 2]
    zj = np.asarray(T_world_j, dtype=np.float64)[:3, 2]
    c = float(zi @ zj / (np.linalg.norm(zi) * np.linalg.norm(zj)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
