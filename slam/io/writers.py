"""Write RGB-D frames as a dataset folder in one of the public layouts the readers understand.

Layouts (``N`` frames; ``ts`` the frame timestamp with 6 decimals; poses are ``T_world_cam``):

- ``tum``: ``rgb/<ts>.png``, ``depth/<ts_d>.png`` (uint16, 5000 per metre), ``rgb.txt``,
  ``depth.txt`` (TUM headers, ``ts path`` lines), ``groundtruth.txt``
  (``ts tx ty tz qx qy qz qw``), ``intrinsics.json``. Depth stamps ``ts_d`` are offset from the
  colour stamps by 2-12 ms, as on the real sensor (the images themselves are registered and
  taken at the colour stamp, so readers must associate by timestamp, not by name).
- ``icl_nuim`` (the TUM-compatible release): ``rgb/<n>.png``, ``depth/<n>.png`` (5000 per
  metre), ``associations.txt`` (``n depth/n.png n rgb/n.png``, stamps are frame numbers at
  30 Hz), ``<name>.gt.freiburg`` (``n tx ty tz qx qy qz qw``), plus ``intrinsics.json`` (the real
  release has fixed intrinsics; ours are the renderer's).
- ``redwood`` (Open3D reconstruction system): ``color/000000.jpg`` (JPEG quality 95, 4:4:4),
  ``depth/000000.png`` (uint16 millimetres), ``camera_intrinsic.json``, ``trajectory.log``
  (Open3D/Redwood .log: a line ``i i i+1``, then the 4x4 camera-to-world matrix, per frame).
- ``seven_scenes``: ``frame-000000.color.png``, ``frame-000000.depth.png`` (uint16 millimetres,
  65535 = invalid), ``frame-000000.pose.txt`` (4x4 camera-to-world), plus ``intrinsics.json``.
- ``generic``: ``color/000000.png``, ``depth/000000.png`` (uint16 millimetres),
  ``intrinsics.json`` with ``depth_scale`` and ``fps``; no poses.

``intrinsics.json`` / ``camera_intrinsic.json`` are :meth:`Intrinsics.to_open3d_json`. Images are
written with ``cv2.imwrite`` (colour converted RGB -> BGR) on a small thread pool; text files are
written atomically (:func:`slam.io.atomic.atomic_write_text`: a temporary file in the same
folder, then ``os.replace``, with the permissions the umask gives). Depth that cannot
be stored (0, negative, NaN, too far for uint16) becomes the layout's invalid value.
"""

from __future__ import annotations

import json
import logging
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Iterable, Optional

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from slam.errors import SlamError
from slam.io.atomic import atomic_write_text
from slam.types import Frame, Intrinsics

log = logging.getLogger(__name__)

LAYOUTS = ("tum", "icl_nuim", "redwood", "seven_scenes", "generic")
"""Names accepted by :func:`write_dataset`."""

_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]
# Quality 95 without chroma subsampling: half the colour error of OpenCV's default 4:2:0.
_JPEG = [cv2.IMWRITE_JPEG_QUALITY, 95, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
_MAX_PENDING = 12  # images queued for the writer threads before the producer waits

# What a layout writes, so that overwrite=True removes stale frames of an earlier, longer write.
_LAYOUT_GLOBS = {
    "tum": ("rgb/*.png", "depth/*.png", "rgb.txt", "depth.txt", "groundtruth.txt", "intrinsics.json"),
    "icl_nuim": ("rgb/*.png", "depth/*.png", "associations.txt", "*.gt.freiburg", "intrinsics.json"),
    "redwood": ("color/*.jpg", "depth/*.png", "camera_intrinsic.json", "trajectory.log"),
    "seven_scenes": ("frame-*.color.png", "frame-*.depth.png", "frame-*.pose.txt", "intrinsics.json"),
    "generic": ("color/*.png", "depth/*.png", "intrinsics.json"),
}


def depth_to_uint16(depth: np.ndarray, units_per_metre: float, invalid: int = 0) -> np.ndarray:
    """float metres (0/NaN/negative = invalid) -> uint16 raw units, unstorable values -> ``invalid``."""
    raw = np.rint(np.asarray(depth, dtype=np.float64) * units_per_metre)
    bad = ~np.isfinite(raw) | (raw <= 0) | (raw >= 65535)
    raw[bad] = invalid
    return raw.astype(np.uint16)


def pose_to_tum(pose: np.ndarray) -> list[float]:
    """4x4 T_world_cam -> [tx, ty, tz, qx, qy, qz, qw] (scipy quaternion, qw >= 0)."""
    q = Rotation.from_matrix(pose[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    return [float(v) for v in pose[:3, 3]] + [float(v) for v in q]


def _num(value: float) -> str:
    """Full-precision (round-trip) decimal text of a float."""
    return repr(float(value))


def _matrix_lines(pose: np.ndarray) -> str:
    return "".join(" ".join(_num(v) for v in row) + "\n" for row in np.asarray(pose, dtype=np.float64))


class _ImageSink:
    """cv2.imwrite on a thread pool (encoding overlaps with producing the next frame)."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="imwrite")
        self._pending: deque[Future] = deque()

    def put(self, path: Path, image: np.ndarray, params: list[int]) -> None:
        while len(self._pending) >= _MAX_PENDING:
            self._pending.popleft().result()
        self._pending.append(self._pool.submit(_imwrite, path, image, params))

    def close(self) -> None:
        try:
            while self._pending:
                self._pending.popleft().result()
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)


def _imwrite(path: Path, image: np.ndarray, params: list[int]) -> None:
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"could not write image {path}")


def _bgr(rgb: np.ndarray) -> np.ndarray:
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"colour images must be HxWx3 uint8 RGB, got {rgb.dtype} with shape {rgb.shape}")
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


def write_dataset(
    out_dir: Path,
    frames: Iterable[Frame],
    intrinsics: Intrinsics,
    poses: Optional[np.ndarray],
    layout: str = "tum",
    progress: bool = False,
    overwrite: bool = False,
    name: Optional[str] = None,
) -> Path:
    """Write ``frames`` into ``out_dir`` in ``layout`` (see the module docstring); returns out_dir.

    frames: Frames with rgb HxWx3 uint8 RGB, depth HxW float32 metres (0 = invalid) and
    timestamps in seconds, consumed lazily (a generator that renders on demand is fine).
    poses: (N, 4, 4) float64 ``T_world_cam`` aligned with frames, or None (no ground truth
    files are written). name: the ICL ground-truth file stem (default: the folder name).

    A non-empty ``out_dir`` is refused unless ``overwrite`` (which first deletes the files this
    layout writes, so no stale frames of an earlier run stay behind). Raises ValueError for an
    unknown layout or inconsistent input, SlamError for a non-empty folder.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown dataset layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
    out_dir = Path(out_dir)
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must be (N, 4, 4) T_world_cam, got shape {poses.shape}")
        if hasattr(frames, "__len__") and len(frames) != len(poses):  # type: ignore[arg-type]
            raise ValueError(f"{len(frames)} frames but {len(poses)} poses")  # type: ignore[arg-type]
    _prepare(out_dir, layout, overwrite)
    writer = _WRITERS[layout](out_dir, intrinsics, name or out_dir.name)
    sink = _ImageSink()
    stamps: list[float] = []
    total = len(poses) if poses is not None else getattr(frames, "__len__", lambda: None)()
    try:
        for frame in tqdm(frames, total=total, disable=not progress, unit="frame", desc=f"writing {layout}"):
            n = len(stamps)
            if poses is not None and n >= len(poses):
                raise ValueError(f"more frames than the {len(poses)} poses given")
            _check_frame(frame, intrinsics)
            writer.frame(sink, n, frame)
            stamps.append(float(frame.timestamp))
    finally:
        sink.close()
    if poses is not None and len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} frames but {len(poses)} poses")
    writer.finish(np.asarray(stamps, dtype=np.float64), poses)
    log.info("wrote %d frames to %s (%s layout)", len(stamps), out_dir, layout)
    return out_dir


def _prepare(out_dir: Path, layout: str, overwrite: bool) -> None:
    if out_dir.exists() and any(out_dir.iterdir()):
        if not overwrite:
            raise SlamError(f"{out_dir} exists and is not empty; choose a new folder or allow overwriting")
        for pattern in _LAYOUT_GLOBS[layout]:
            for path in out_dir.glob(pattern):
                if path.is_file():
                    path.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)


def _check_frame(frame: Frame, intrinsics: Intrinsics) -> None:
    size = (intrinsics.height, intrinsics.width)
    if frame.rgb.shape[:2] != size or frame.depth.shape != size:
        raise ValueError(
            f"frame {frame.index}: rgb {frame.rgb.shape} / depth {frame.depth.shape} do not match the "
            f"intrinsics' {intrinsics.width}x{intrinsics.height}"
        )


class _Layout:
    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        self.root, self.intrinsics, self.name = root, intrinsics, name

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        raise NotImplementedError

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        raise NotImplementedError

    def intrinsics_json(self, filename: str = "intrinsics.json", **extra) -> None:
        data = {**self.intrinsics.to_open3d_json(), **extra}
        atomic_write_text(self.root / filename, json.dumps(data, indent=2) + "\n")


class _Tum(_Layout):
    """TUM RGB-D: images named by timestamp, lists and ground truth by timestamp."""

    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        super().__init__(root, intrinsics, name)
        for sub in ("rgb", "depth"):
            (root / sub).mkdir(exist_ok=True)
        self._offsets = np.random.default_rng(0)  # fixed: the same frames give the same files
        self._rgb: list[str] = []
        self._depth: list[str] = []
        self._last_rgb_stamp = self._last_depth_stamp = -np.inf

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        ts = round(float(frame.timestamp), 6)
        if ts <= self._last_rgb_stamp:
            raise ValueError(f"frame {n}: timestamps must increase by at least 1 us for the TUM layout "
                             f"({ts:.6f} after {self._last_rgb_stamp:.6f})")
        offset = float(self._offsets.uniform(0.002, 0.012) * self._offsets.choice([-1.0, 1.0]))
        ts_depth = max(round(ts + offset, 6), round(self._last_depth_stamp + 1e-6, 6))
        self._last_rgb_stamp, self._last_depth_stamp = ts, ts_depth
        rgb_name, depth_name = f"rgb/{ts:.6f}.png", f"depth/{ts_depth:.6f}.png"
        sink.put(self.root / rgb_name, _bgr(frame.rgb), _PNG)
        sink.put(self.root / depth_name, depth_to_uint16(frame.depth, 5000.0), _PNG)
        self._rgb.append(f"{ts:.6f} {rgb_name}\n")
        self._depth.append(f"{ts_depth:.6f} {depth_name}\n")

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        source = "# file: 'slam-app synthetic'\n"
        atomic_write_text(self.root / "rgb.txt", "# color images\n" + source + "# timestamp filename\n"
                          + "".join(self._rgb))
        atomic_write_text(self.root / "depth.txt", "# depth maps\n" + source + "# timestamp filename\n"
                          + "".join(self._depth))
        if poses is not None:
            lines = [f"{ts:.6f} " + " ".join(_num(v) for v in pose_to_tum(p)) + "\n" for ts, p in zip(stamps, poses)]
            atomic_write_text(self.root / "groundtruth.txt", "# ground truth trajectory\n" + source
                              + "# timestamp tx ty tz qx qy qz qw\n" + "".join(lines))
        self.intrinsics_json()


class _IclNuim(_Layout):
    """ICL-NUIM, TUM-compatible release: frames numbered from 0, stamps are frame numbers."""

    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        super().__init__(root, intrinsics, name)
        for sub in ("rgb", "depth"):
            (root / sub).mkdir(exist_ok=True)

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        sink.put(self.root / f"rgb/{n}.png", _bgr(frame.rgb), _PNG)
        sink.put(self.root / f"depth/{n}.png", depth_to_uint16(frame.depth, 5000.0), _PNG)

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        atomic_write_text(self.root / "associations.txt",
                          "".join(f"{n} depth/{n}.png {n} rgb/{n}.png\n" for n in range(len(stamps))))
        if poses is not None:
            lines = [f"{n} " + " ".join(_num(v) for v in pose_to_tum(p)) + "\n" for n, p in enumerate(poses)]
            atomic_write_text(self.root / f"{self.name}.gt.freiburg", "".join(lines))
        self.intrinsics_json()


class _Redwood(_Layout):
    """Open3D reconstruction-system input: color/, depth/ (mm), camera_intrinsic.json, .log."""

    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        super().__init__(root, intrinsics, name)
        for sub in ("color", "depth"):
            (root / sub).mkdir(exist_ok=True)

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        sink.put(self.root / f"color/{n:06d}.jpg", _bgr(frame.rgb), _JPEG)
        sink.put(self.root / f"depth/{n:06d}.png", depth_to_uint16(frame.depth, 1000.0), _PNG)

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        self.intrinsics_json("camera_intrinsic.json")
        if poses is not None:
            # Open3D's write_pinhole_camera_trajectory and the Redwood spec: "i i i+1" (the third
            # number is the 1-based frame number), then T_world_cam row by row.
            text = "".join(f"{i} {i} {i + 1}\n" + _matrix_lines(p) for i, p in enumerate(poses))
            atomic_write_text(self.root / "trajectory.log", text)


class _SevenScenes(_Layout):
    """Microsoft 7-Scenes: frame-NNNNNN.{color.png, depth.png (mm, 65535 invalid), pose.txt}."""

    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        super().__init__(root, intrinsics, name)
        self._poses_pending: list[str] = []

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        sink.put(self.root / f"frame-{n:06d}.color.png", _bgr(frame.rgb), _PNG)
        sink.put(self.root / f"frame-{n:06d}.depth.png", depth_to_uint16(frame.depth, 1000.0, invalid=65535), _PNG)

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        if poses is not None:
            for n, p in enumerate(poses):
                atomic_write_text(self.root / f"frame-{n:06d}.pose.txt", _matrix_lines(p))
        self.intrinsics_json()


class _Generic(_Layout):
    """Plain numbered colour/depth PNGs with an intrinsics file; no ground truth."""

    def __init__(self, root: Path, intrinsics: Intrinsics, name: str) -> None:
        super().__init__(root, intrinsics, name)
        for sub in ("color", "depth"):
            (root / sub).mkdir(exist_ok=True)

    def frame(self, sink: _ImageSink, n: int, frame: Frame) -> None:
        sink.put(self.root / f"color/{n:06d}.png", _bgr(frame.rgb), _PNG)
        sink.put(self.root / f"depth/{n:06d}.png", depth_to_uint16(frame.depth, 1000.0), _PNG)

    def finish(self, stamps: np.ndarray, poses: Optional[np.ndarray]) -> None:
        steps = np.diff(stamps)
        fps = float(round(1.0 / np.median(steps), 3)) if len(steps) and np.median(steps) > 0 else 30.0
        self.intrinsics_json(depth_scale=1000.0, fps=fps)


_WRITERS: dict[str, Callable[[Path, Intrinsics, str], _Layout]] = {
    "tum": _Tum,
    "icl_nuim": _IclNuim,
    "redwood": _Redwood,
    "seven_scenes": _SevenScenes,
    "generic": _Generic,
}
