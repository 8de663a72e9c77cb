"""Trajectory file formats: TUM, KITTI and Open3D ``.log``.

All poses are camera-to-world (T_world_cam), 4x4 float64. Every reader accepts a path or an
open text stream and raises TrajectoryFormatError naming the line; every writer writes full
precision (``repr`` of float64) so that a round trip is exact.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import IO, Iterator, Union

import numpy as np
from scipy.spatial.transform import Rotation

from slam.errors import TrajectoryFormatError
from slam.io.atomic import atomic_write_text
from slam.types import Trajectory

Source = Union[str, Path, IO[str]]


def _lines(source: Source) -> Iterator[tuple[int, str, str]]:
    """(line number, stripped line, source name) for non-empty, non-comment lines."""
    if isinstance(source, (str, Path)):
        name = str(source)
        try:
            text = Path(source).read_text()
        except FileNotFoundError:
            raise TrajectoryFormatError(f"{name}: file not found") from None
        except UnicodeDecodeError:
            raise TrajectoryFormatError(f"{name}: not a text file") from None
        stream: IO[str] = io.StringIO(text)
    else:
        name = getattr(source, "name", "<stream>")
        stream = source
    for number, line in enumerate(stream, start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line, name


def _floats(line: str, count: int, number: int, name: str, what: str) -> list[float]:
    parts = line.replace(",", " ").split()
    if len(parts) != count:
        raise TrajectoryFormatError(
            f"{name}:{number}: expected {count} numbers ({what}), found {len(parts)}: {line[:80]!r}"
        )
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise TrajectoryFormatError(f"{name}:{number}: not a number in {line[:80]!r}") from None
    if not np.all(np.isfinite(values)):
        raise TrajectoryFormatError(f"{name}:{number}: NaN or infinite value in {line[:80]!r}")
    return values


def pose_from_tum(values: list[float] | np.ndarray) -> np.ndarray:
    """4x4 pose from ``tx ty tz qx qy qz qw`` (Hamilton quaternion, any norm > 0)."""
    t, q = np.asarray(values[:3], float), np.asarray(values[3:7], float)
    norm = np.linalg.norm(q)
    if norm < 1e-9:
        raise ValueError("zero quaternion")
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    pose[:3, 3] = t
    return pose


def pose_to_tum(pose: np.ndarray) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` (qw >= 0) of a 4x4 pose."""
    q = Rotation.from_matrix(pose[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return np.concatenate([pose[:3, 3], q])


def read_tum(source: Source) -> Trajectory:
    """Read ``timestamp tx ty tz qx qy qz qw`` lines ('#' comments allowed)."""
    stamps, poses = [], []
    for number, line, name in _lines(source):
        values = _floats(line, 8, number, name, "timestamp tx ty tz qx qy qz qw")
        try:
            poses.append(pose_from_tum(values[1:]))
        except ValueError:
            raise TrajectoryFormatError(f"{name}:{number}: zero-length quaternion") from None
        stamps.append(values[0])
    return Trajectory(np.array(stamps), np.array(poses).reshape(-1, 4, 4))


def format_tum(trajectory: Trajectory, header: str | None = "timestamp tx ty tz qx qy qz qw") -> str:
    """The TUM text of a trajectory, full precision (evo reads it)."""
    out = [f"# {header}\n"] if header else []
    for stamp, pose in zip(trajectory.timestamps, trajectory.poses):
        out.append(" ".join(repr(float(v)) for v in [stamp, *pose_to_tum(pose)]) + "\n")
    return "".join(out)


def write_tum(trajectory: Trajectory, target: Union[str, Path, IO[str]]) -> None:
    """Write a TUM file (atomically for a path)."""
    _write(format_tum(trajectory), target)


def read_kitti(source: Source, times: Source | None = None) -> Trajectory:
    """Read KITTI poses (12 numbers a line: the top 3x4 of T_world_cam, row-major).

    ``times`` is the optional KITTI ``times.txt`` (one timestamp a line); without it the
    timestamps are the line indices.
    """
    poses = []
    for number, line, name in _lines(source):
        pose = np.eye(4)
        pose[:3, :] = np.array(_floats(line, 12, number, name, "3x4 row-major pose")).reshape(3, 4)
        poses.append(pose)
    if times is None:
        stamps = np.arange(len(poses), dtype=np.float64)
    else:
        stamps = np.array([_floats(l, 1, n, nm, "timestamp")[0] for n, l, nm in _lines(times)])
        if len(stamps) != len(poses):
            raise TrajectoryFormatError(
                f"KITTI times file has {len(stamps)} timestamps but the poses file {len(poses)} poses"
            )
    return Trajectory(stamps, np.array(poses).reshape(-1, 4, 4))


def write_kitti(
    trajectory: Trajectory, target: Union[str, Path, IO[str]], times: Union[str, Path, IO[str], None] = None
) -> None:
    """Write KITTI poses and, if ``times`` is given, the matching times file."""
    text = "".join(
        " ".join(repr(float(v)) for v in pose[:3, :].reshape(-1)) + "\n" for pose in trajectory.poses
    )
    _write(text, target)
    if times is not None:
        _write("".join(f"{float(t)!r}\n" for t in trajectory.timestamps), times)


def read_log(source: Source, rate_hz: float = 30.0) -> Trajectory:
    """Read an Open3D / Redwood ``.log``: per frame a line ``id id n`` and 4 rows of T_world_cam.

    Timestamps are ``frame id / rate_hz`` (the format has none). A frame cut short, a header
    that is not three integers or a matrix whose last row is not ``0 0 0 1`` raises
    TrajectoryFormatError naming the line.
    """
    lines = list(_lines(source))
    stamps, poses = [], []
    for k in range(0, len(lines), 5):
        number, header, name = lines[k]
        parts = header.split()
        if len(parts) != 3 or not all(p.lstrip("-").isdigit() for p in parts):
            raise TrajectoryFormatError(
                f"{name}:{number}: expected a frame header 'id id n' (3 integers), got {header[:80]!r}"
            )
        block = lines[k + 1 : k + 5]
        if len(block) < 4:
            raise TrajectoryFormatError(
                f"{name}:{number}: the frame with header {header!r} has {len(block)} of 4 matrix "
                f"rows before the file ends ({len(lines)} lines, not a multiple of 5: a header "
                f"line + 4 matrix rows per frame)"
            )
        rows = [_floats(l, 4, n, nm, "matrix row") for n, l, nm in block]
        if not np.allclose(rows[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            last_number, last_line, _ = block[3]
            raise TrajectoryFormatError(
                f"{name}:{last_number}: the last matrix row must be '0 0 0 1', got {last_line[:80]!r}"
            )
        stamps.append(int(parts[0]) / rate_hz)
        poses.append(np.array(rows))
    return Trajectory(np.array(stamps), np.array(poses).reshape(-1, 4, 4))


def write_log(trajectory: Trajectory, target: Union[str, Path, IO[str]], rate_hz: float = 30.0) -> None:
    """Write an Open3D ``.log``; the frame id is ``round(timestamp * rate_hz)``."""
    n = len(trajectory)
    out = []
    for stamp, pose in zip(trajectory.timestamps, trajectory.poses):
        frame_id = int(round(stamp * rate_hz))
        out.append(f"{frame_id} {frame_id} {n}\n")
        out.extend(" ".join(repr(float(v)) for v in row) + "\n" for row in pose)
    _write("".join(out), target)


def _write(text: str, target: Union[str, Path, IO[str]]) -> None:
    if isinstance(target, (str, Path)):
        atomic_write_text(target, text)
    else:
        target.write(text)


def interpolate_poses(timestamps: np.ndarray, poses: np.ndarray, times: np.ndarray | float) -> np.ndarray:
    """Camera poses at arbitrary ``times`` (seconds) along a sampled walk.

    timestamps: (N,) increasing seconds; poses: (N, 4, 4) T_world_cam (camera-to-world,
    metres). Between two samples the rotation is slerped and the translation interpolated
    linearly. Outside the walk the end pose is held (clamped, not extrapolated: the walks ease
    in and out, so the camera is nearly still there). A time equal to a sample's stamp returns
    that sample's pose exactly (bit for bit), so frames rendered at the sample times sit exactly
    on the ground truth. Returns (..., 4, 4) float64 with the shape of ``times`` in front.
    """
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    query = np.asarray(times, dtype=np.float64)
    flat = query.reshape(-1)
    if len(ts) == 1:
        return np.broadcast_to(poses[0], (*query.shape, 4, 4)).copy()
    i = np.clip(np.searchsorted(ts, flat, side="right") - 1, 0, len(ts) - 2)
    alpha = np.clip((flat - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0)
    out = poses[i].copy()
    out[alpha == 1.0] = poses[i + 1][alpha == 1.0]
    mid = (alpha > 0.0) & (alpha < 1.0)
    if mid.any():
        a, j, k = alpha[mid], i[mid], i[mid] + 1
        r0 = poses[j, :3, :3]
        rel = Rotation.from_matrix(np.einsum("nji,njk->nik", r0, poses[k, :3, :3])).as_rotvec()
        out[mid, :3, :3] = np.einsum("nij,njk->nik", r0, Rotation.from_rotvec(rel * a[:, None]).as_matrix())
        out[mid, :3, 3] = (1.0 - a[:, None]) * poses[j, :3, 3] + a[:, None] * poses[k, :3, 3]
    return out.reshape(*query.shape, 4, 4)


def poses_within(timestamps: np.ndarray, poses: np.ndarray, times: np.ndarray, max_dt: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`interpolate_poses` at the ``times`` that lie on a sample or between two samples
    each within ``max_dt`` seconds of them (no hold at the ends, no bridging of gaps): the
    indices of those times and their (M, 4, 4) poses. ``timestamps`` sorted ascending."""
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    query = np.asarray(times, dtype=np.float64).reshape(-1)
    right = np.searchsorted(ts, query)
    inside = (right > 0) & (right < len(ts))
    left, right = np.clip(right - 1, 0, len(ts) - 1), np.clip(right, 0, len(ts) - 1)
    close = inside & (query - ts[left] <= max_dt) & (ts[right] - query <= max_dt)
    found = np.flatnonzero(close | np.isin(query, ts))
    return found, interpolate_poses(ts, poses, query[found]).reshape(-1, 4, 4)
