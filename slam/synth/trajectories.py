"""Smooth, walking-speed ground-truth camera trajectories through the synthetic scenes.

A trajectory is described as a list of :class:`Leg` s: floor waypoints (x, y in metres, world
frame, z up), a walking speed, a camera height and where the camera looks (at a fixed point, or
ahead along the path with a pitch and a yaw offset). It becomes a :class:`slam.types.Trajectory`
like this:

1. a centripetal Catmull-Rom spline through all waypoints (no overshoot, no cusps), sampled
   densely and re-parametrised by arc length;
2. a speed profile (leg speeds, blended over ~1 m, easing in at the start and out at the end)
   integrated to time, then sampled at ``fps``;
3. gaze directions per frame from each leg's rule, followed at no more than
   :data:`MAX_TURN_RATE_DEG` and smoothed over time (Gaussian, 0.3 s) so that turns of the head
   are gradual, plus a slight head bob and a smoothed jitter of a degree;
4. camera axes in the OpenCV convention (x right, y down, z = viewing direction), giving
   ``T_world_cam`` (camera-to-world, float64).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from slam.types import Trajectory

FPS = 30.0
MAX_TURN_RATE_DEG = 45.0
"""Fastest change of heading and of pitch (degrees/s each) when the gaze rule jumps, e.g. from a
look-at point to ahead."""


@dataclass(frozen=True)
class LookAt:
    """Keep the camera pointed at a world point (x, y, z), metres."""

    target: tuple[float, float, float]


@dataclass(frozen=True)
class Ahead:
    """Look along the walking direction, turned ``yaw_deg`` to the left and ``pitch_deg`` up."""

    pitch_deg: float = -12.0
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Leg:
    """A stretch of the walk: waypoints (continuing from the previous leg's last one)."""

    waypoints: tuple[tuple[float, float], ...]
    gaze: LookAt | Ahead = Ahead()
    speed: float = 0.6
    height: float = 1.45


def catmull_rom(points: np.ndarray, samples_per_segment: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Centripetal Catmull-Rom curve through ``points`` (K, 2).

    Returns (dense points (M, 2), segment index (M,) of each point, segment k joins
    points[k] and points[k+1]).
    """
    pts = np.asarray(points, dtype=np.float64)
    ext = np.concatenate([2 * pts[:1] - pts[1:2], pts, 2 * pts[-1:] - pts[-2:-1]])
    out, seg = [], []
    for k in range(len(pts) - 1):
        p0, p1, p2, p3 = ext[k : k + 4]
        t0 = 0.0
        t1 = t0 + max(np.linalg.norm(p1 - p0), 1e-6) ** 0.5
        t2 = t1 + max(np.linalg.norm(p2 - p1), 1e-6) ** 0.5
        t3 = t2 + max(np.linalg.norm(p3 - p2), 1e-6) ** 0.5
        t = np.linspace(t1, t2, samples_per_segment, endpoint=False)[:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
        seg.append(np.full(samples_per_segment, k))
    out.append(pts[-1:])
    seg.append(np.array([len(pts) - 2]))
    return np.concatenate(out), np.concatenate(seg)


def look_rotation(forward: np.ndarray, roll: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) viewing directions (+ roll, radians) -> (N, 3, 3) rotations R_world_cam.

    Columns are the camera axes in world coordinates: x right, y down, z = forward, with the
    world z axis up (so a level camera has its y axis pointing at -z).
    """
    z = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    if roll is not None:
        c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
        x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z], axis=2)


def _rate_limited(directions: np.ndarray, max_step: float) -> np.ndarray:
    """Follow unit vectors (N, 3) changing azimuth and elevation by at most ``max_step`` radians
    per sample each (limiting the azimuth bounds the camera's turn about the vertical, which is
    what a steeply pitched camera feels as its rotation rate)."""
    az = np.unwrap(np.arctan2(directions[:, 1], directions[:, 0]))
    el = np.arctan2(directions[:, 2], np.linalg.norm(directions[:, :2], axis=1))
    out_az, out_el = np.empty_like(az), np.empty_like(el)
    a, e = az[0], el[0]
    for k in range(len(az)):
        a += np.clip(az[k] - a, -max_step, max_step)
        e += np.clip(el[k] - e, -max_step, max_step)
        out_az[k], out_el[k] = a, e
    return np.stack([np.cos(out_el) * np.cos(out_az), np.cos(out_el) * np.sin(out_az), np.sin(out_el)], axis=1)


def make_trajectory(legs: list[Leg], seed: int, fps: float = FPS, start_time: float = 0.0) -> Trajectory:
    """The full trajectory of ``legs`` (see the module docstring); deterministic for ``seed``."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 7_411]))
    points, leg_of_point = [], []
    for k, leg in enumerate(legs):
        for wp in leg.waypoints:
            points.append(wp)
            leg_of_point.append(k)
    points = np.asarray(points, dtype=np.float64)
    leg_of_point = np.asarray(leg_of_point)
    dense, seg = catmull_rom(points)
    leg_of_dense = leg_of_point[np.minimum(seg + 1, len(points) - 1)]
    steps = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    keep = np.concatenate([[True], steps > 1e-9])
    dense, arc, leg_of_dense = dense[keep], arc[keep], leg_of_dense[keep]
    length = arc[-1]

    # speed along the arc: leg speeds blended over ~1 m, easing in and out over ~0.8 m
    ds = 0.01
    s_grid = np.arange(0.0, length + ds, ds)
    leg_s = leg_of_dense[np.clip(np.searchsorted(arc, s_grid), 0, len(arc) - 1)]
    speed = np.array([legs[k].speed for k in leg_s], dtype=np.float64)
    speed = gaussian_filter1d(speed, sigma=0.5 / ds, mode="nearest")
    ease = np.clip(np.minimum(s_grid, length - s_grid) / 0.8, 0.0, 1.0)
    speed = speed * (0.25 + 0.75 * np.sin(0.5 * np.pi * ease))
    time_of_s = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (speed[1:] + speed[:-1])))])
    duration = time_of_s[-1]
    n = int(np.floor(duration * fps)) + 1
    t = np.arange(n) / fps
    s = np.interp(t, time_of_s, s_grid)
    xy = np.stack([np.interp(s, arc, dense[:, 0]), np.interp(s, arc, dense[:, 1])], axis=1)
    leg_idx = leg_of_dense[np.clip(np.searchsorted(arc, s), 0, len(arc) - 1)]

    sigma = 0.3 * fps
    height = gaussian_filter1d(np.array([legs[k].height for k in leg_idx]), sigma=1.0 * fps, mode="nearest")
    walk_phase = 2 * np.pi * 1.8 * t
    walking = np.clip(np.gradient(s, t) / 0.3, 0.0, 1.0)
    height = height + 0.01 * np.sin(walk_phase) * walking
    pos = np.concatenate([xy, height[:, None]], axis=1)

    ahead = np.gradient(xy, axis=0)
    ahead = gaussian_filter1d(ahead, sigma=0.25 * fps, axis=0, mode="nearest")
    ahead /= np.maximum(np.linalg.norm(ahead, axis=1, keepdims=True), 1e-9)
    gaze = np.empty((n, 3))
    for k, leg in enumerate(legs):
        sel = leg_idx == k
        if not sel.any():
            continue
        if isinstance(leg.gaze, LookAt):
            gaze[sel] = np.asarray(leg.gaze.target)[None, :] - pos[sel]
        else:
            yaw, pitch = np.radians(leg.gaze.yaw_deg), np.radians(leg.gaze.pitch_deg)
            a = ahead[sel]
            c, sn = np.cos(yaw), np.sin(yaw)
            h = np.stack([c * a[:, 0] - sn * a[:, 1], sn * a[:, 0] + c * a[:, 1]], axis=1)
            gaze[sel] = np.concatenate([h * np.cos(pitch), np.full((len(h), 1), np.sin(pitch))], axis=1)
    gaze /= np.linalg.norm(gaze, axis=1, keepdims=True)
    gaze = _rate_limited(gaze, np.radians(MAX_TURN_RATE_DEG) / fps)
    gaze = gaussian_filter1d(gaze, sigma=sigma, axis=0, mode="nearest")

    # a degree of smoothed hand/head jitter in yaw and pitch, half that in roll
    jitter = gaussian_filter1d(rng.standard_normal((n, 3)), sigma=0.3 * fps, axis=0, mode="nearest")
    jitter *= np.radians([1.0, 0.7, 0.5]) / max(np.std(jitter), 1e-9)
    yaw, pitch = jitter[:, 0], jitter[:, 1]
    horiz = np.linalg.norm(gaze[:, :2], axis=1)
    az = np.arctan2(gaze[:, 1], gaze[:, 0]) + yaw
    el = np.arctan2(gaze[:, 2], horiz) + pitch
    forward = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)
    rot = look_rotation(forward, roll=jitter[:, 2])
    # a little sideways sway with the gait
    pos = pos + rot[:, :, 0] * (0.006 * np.sin(0.5 * walk_phase) * walking)[:, None]

    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = pos
    return Trajectory(timestamps=start_time + t, poses=poses)

