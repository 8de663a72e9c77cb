"""CPU RGB-D rendering of a synthetic scene with Open3D's RaycastingScene, and whole datasets.

One ray per pixel through the pixel centre (OpenCV pinhole, no distortion). Ray directions
have camera-z component 1, so the ray parameter of a hit *is* the z-depth that an RGB-D camera
reports. Colour comes from the scene's baked texture atlas: the hit's barycentric coordinates
give metric texture coordinates, sampled bilinearly (``cv2.remap``) and clamped to the hit
surface's own texture. With the ``ideal`` sensor, depth is rendered registered to the colour
camera, from the same pose, in the same metric world frame as the ground-truth poses;
:class:`SensorRenderer` renders a :class:`slam.synth.sensor.SensorModel` instead (depth from its
own camera, pose and time, biased, optionally registered; see that module).
"""

from __future__ import annotations

import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, NamedTuple, Optional

import cv2
import numpy as np
import open3d as o3d

from slam.errors import SlamError
from slam.io.atomic import atomic_write_text
from slam.io.registration import DepthRegistration
from slam.io.writers import write_dataset
from slam.synth.noise import KinectNoise, NoiseBank, colour_noise
from slam.synth.scenes import Scene, build_scene
from slam.synth.sensor import SensorModel, get_sensor
from slam.io.trajectory import interpolate_poses
from slam.types import Frame, Intrinsics, Trajectory

log = logging.getLogger(__name__)

SYNTH_START_TIME = 1_600_000_000.0
"""Timestamp (s) of the first frame of a rendered dataset: TUM-like large stamps."""


def camera_intrinsics(width: int = 640, height: int = 480) -> Intrinsics:
    """The synthetic Kinect-like camera: fx = fy = 525 and centred principal point at 640x480,
    scaled to other sizes (fx = 525 * width / 640, fy = 525 * height / 480)."""
    if width < 8 or height < 8:
        raise ValueError(f"image size {width}x{height} is too small")
    return Intrinsics(width=int(width), height=int(height), fx=525.0 * width / 640.0, fy=525.0 * height / 480.0,
                      cx=(width - 1) / 2.0, cy=(height - 1) / 2.0)


def frame_rng(seed: int, index: int) -> np.random.Generator:
    """The noise generator of frame ``index``: frames are independent of rendering order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 99_991, int(index)]))


class RenderedView(NamedTuple):
    """rgb HxWx3 uint8 RGB; depth_clean / depth_noisy HxW float32 metres (0 = no depth)."""

    rgb: np.ndarray
    depth_clean: np.ndarray
    depth_noisy: np.ndarray


class Renderer:
    """Renders views of a scene for one camera.

    noise: the depth sensor model (None: depth_noisy is the clean depth); rgb_noise: sensor
    noise of the colour image in grey levels (0: none).
    """

    def __init__(self, scene: Scene, intrinsics: Intrinsics, noise: Optional[KinectNoise] = KinectNoise(),
                 rgb_noise: float = 2.0) -> None:
        self.scene, self.intrinsics = scene, intrinsics
        self.noise, self.rgb_noise = noise, float(rgb_noise)
        w, h = intrinsics.width, intrinsics.height
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        dirs = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)],
                        axis=-1).reshape(-1, 3)
        # homogeneous pixel rays [dx, dy, 1, 1]: one cv2.transform turns them into (origin, direction)
        self._pixels = np.concatenate([dirs, np.ones((len(dirs), 1))], axis=1).astype(np.float32).reshape(-1, 1, 4)
        self._inv_len = (1.0 / np.linalg.norm(dirs, axis=1)).astype(np.float32)
        self._miss = np.uint32(len(scene.tri_params) - 1)
        self._depth_bank = NoiseBank((h, w), seed=scene.seed)
        self._rgb_bank = NoiseBank((h, w, 3), seed=scene.seed + 1)

    def cast(self, T_world_cam: np.ndarray) -> dict[str, np.ndarray]:
        """Raw ray casting for a camera pose: Open3D's result arrays, one entry per pixel, plus
        the world ray directions (camera-z component 1).

        T_world_cam: 4x4 camera-to-world (metres), or (H, 4, 4) one pose per image row (a
        rolling shutter).
        """
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.ndim == 3:
            rays = self._row_rays(T)
        else:
            m = np.zeros((6, 4), np.float32)
            m[:3, 3] = T[:3, 3]
            m[3:, :3] = T[:3, :3]
            rays = cv2.transform(self._pixels, m).reshape(-1, 6)
        out = self.scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        result = {k: v.numpy() for k, v in out.items()}
        result["directions"] = rays[:, 3:]
        return result

    def _row_rays(self, T: np.ndarray) -> np.ndarray:
        """(H*W, 6) float32 rays [origin, direction] with every image row from its own pose."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if T.shape != (h, 4, 4):
            raise ValueError(f"per-row poses must be ({h}, 4, 4), got {T.shape}")
        dirs = self._pixels[:, 0, :3].reshape(h, w, 3)
        d = np.matmul(dirs, T[:, :3, :3].transpose(0, 2, 1).astype(np.float32))  # row h: dirs @ R_h^T
        o = np.broadcast_to(T[:, None, :3, 3].astype(np.float32), (h, w, 3))
        return np.ascontiguousarray(np.concatenate([o, d], axis=-1).reshape(-1, 6), dtype=np.float32)

    def render_depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Clean z-depth only (HxW float32 metres, 0 where no surface is hit): the fast path."""
        t = self.cast(T_world_cam)["t_hit"]
        return np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(self.intrinsics.height,
                                                                               self.intrinsics.width)

    def render(self, T_world_cam: np.ndarray, rng: Optional[np.random.Generator] = None) -> RenderedView:
        """Colour, clean depth and noisy depth seen from ``T_world_cam`` (4x4 camera-to-world).

        rng drives the sensor noise (pass :func:`frame_rng` for reproducible datasets); None
        renders without any noise.
        """
        return self.shade(self.cast(T_world_cam), rng)

    def shade(self, hit: dict[str, np.ndarray], rng: Optional[np.random.Generator] = None) -> RenderedView:
        """The images from a :meth:`cast` result (split so that casting the next frame can run on
        another core while this one is shaded)."""
        rgb, depth = self.colour_image(hit), self.depth_image(hit)
        if rng is None:
            return RenderedView(rgb, depth, depth.copy())
        noisy = self.noisy_depth(depth, hit, rng)
        return RenderedView(self.noisy_colour(rgb, rng), depth, noisy)

    # The pieces of shade(), also used by SensorRenderer (colour and depth from different casts).
    def _primitives(self, hit: dict[str, np.ndarray]) -> np.ndarray:
        return np.where(np.isfinite(hit["t_hit"]), hit["primitive_ids"], self._miss)

    def colour_image(self, hit: dict[str, np.ndarray]) -> np.ndarray:
        """HxWx3 uint8 RGB of a cast, without sensor noise."""
        h, w = self.intrinsics.height, self.intrinsics.width
        prim = self._primitives(hit)
        bary = hit["primitive_uvs"]
        p = self.scene.tri_params[prim]
        b1, b2 = bary[:, 0], bary[:, 1]
        map_x = np.clip(p[:, 0] + b1 * p[:, 2] + b2 * p[:, 4], p[:, 6], p[:, 7]).reshape(h, w)
        map_y = np.clip(p[:, 1] + b1 * p[:, 3] + b2 * p[:, 5], p[:, 8], p[:, 9]).reshape(h, w)
        return cv2.remap(self.scene.atlas.image, map_x, map_y, cv2.INTER_LINEAR)

    def depth_image(self, hit: dict[str, np.ndarray]) -> np.ndarray:
        """HxW float32 clean z-depth (metres, 0 = nothing hit) of a cast."""
        t = hit["t_hit"]
        return np.where(np.isfinite(t), t, np.float32(0.0)).astype(np.float32).reshape(self.intrinsics.height,
                                                                                          self.intrinsics.width)

    def noisy_depth(self, depth: np.ndarray, hit: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """``depth`` (HxW float32 metres, seen by this cast) through the depth noise model (a
        copy when there is none); incidence angles come from the cast's surface normals."""
        if self.noise is None:
            return depth.copy()
        h, w = self.intrinsics.height, self.intrinsics.width
        normals = self.scene.tri_normals[self._primitives(hit)]
        cos = np.abs(np.einsum("ij,ij->i", normals, hit["directions"])) * self._inv_len
        return self.noise.apply(depth, cos.reshape(h, w), rng, gaussian=self._depth_bank.sample(rng))

    def noisy_colour(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``rgb`` plus this renderer's colour sensor noise."""
        return colour_noise(rgb, rng, self.rgb_noise, gaussian=self._rgb_bank.sample(rng))

    def render_sequence(self, poses: np.ndarray, seed: int) -> Iterator[RenderedView]:
        """Render poses (N, 4, 4) in order with :func:`frame_rng` noise, casting each next frame's
        rays on a worker thread while the current frame is shaded."""
        yield from _prefetched(self.cast, self.shade, poses, seed)


class CameraPoses(NamedTuple):
    """Where the two cameras of a :class:`SensorRenderer` are for one frame: T_world_cam
    (camera-to-world, metres), 4x4 each, or (H, 4, 4) one pose per image row with a rolling
    shutter."""

    colour: np.ndarray
    depth: np.ndarray


class SensorRenderer:
    """Renders frames as a :class:`~slam.synth.sensor.SensorModel` records them.

    Colour comes from the colour camera (``colour_intrinsics`` = :func:`camera_intrinsics` of
    the size) at the frame stamp t; depth from the depth camera (``depth_intrinsics``) at
    ``T_world_color(t + depth_time_offset_s) @ T_color_depth``, biased, through the Kinect noise
    model in the depth camera, then, for a registered model, reprojected into the colour camera.
    Poses between the walk's samples are interpolated (:func:`interpolate_poses`). Two ray casts
    per frame (one when the depth camera coincides with the colour camera).

    Views: rgb HxWx3 uint8; depth_clean = the same depth without bias and noise (same camera,
    time and registration, so depth_noisy - depth_clean is bias plus noise); depth_noisy = what
    the sensor writes. Float32 metres, 0 = hole.
    """

    def __init__(self, scene: Scene, sensor: str | SensorModel, width: int = 640, height: int = 480,
                 noise: Optional[KinectNoise] = KinectNoise(), rgb_noise: float = 2.0) -> None:
        self.scene, self.sensor = scene, get_sensor(sensor)
        self.colour_intrinsics = camera_intrinsics(width, height)
        self.depth_intrinsics = self.sensor.depth_intrinsics(self.colour_intrinsics)
        self.noise, self.rgb_noise = noise, float(rgb_noise)
        self.colour = Renderer(scene, self.colour_intrinsics, noise=noise, rgb_noise=rgb_noise)
        self.depth = (Renderer(scene, self.depth_intrinsics, noise=noise, rgb_noise=rgb_noise)
                      if self.sensor.separate_depth_camera else self.colour)
        self.T_color_depth = self.sensor.extrinsic()
        self._rows = self.sensor.row_time_offsets(height)
        self._register = (DepthRegistration(self.depth_intrinsics, self.colour_intrinsics,
                                            self.sensor.registration_extrinsic()) if self.sensor.registered else None)

    def camera_poses(self, walk: Trajectory, t: float) -> CameraPoses:
        """Both cameras' poses for the frame stamped ``t`` (seconds) on ``walk`` (the colour
        camera's ground-truth trajectory, T_world_color)."""
        if self.sensor.rolling_shutter_s:
            times = t + self._rows
            colour = interpolate_poses(walk.timestamps, walk.poses, times)
            depth = interpolate_poses(walk.timestamps, walk.poses, times + self.sensor.depth_time_offset_s)
        else:
            colour = interpolate_poses(walk.timestamps, walk.poses, t)
            depth = interpolate_poses(walk.timestamps, walk.poses, t + self.sensor.depth_time_offset_s)
        return CameraPoses(colour, depth @ self.T_color_depth)

    def cast(self, walk: Trajectory, t: float) -> tuple[dict, dict]:
        """Colour and depth ray casts of the frame stamped ``t`` (see :meth:`Renderer.cast`)."""
        poses = self.camera_poses(walk, t)
        hit_colour = self.colour.cast(poses.colour)
        return hit_colour, (self.depth.cast(poses.depth) if self.depth is not self.colour else hit_colour)

    def render(self, walk: Trajectory, t: float, rng: Optional[np.random.Generator] = None) -> RenderedView:
        """The frame stamped ``t`` on ``walk``; rng drives the random noise (None: none; the
        systematic defects remain)."""
        return self.shade(*self.cast(walk, t), rng)

    def shade(self, hit_colour: dict, hit_depth: dict, rng: Optional[np.random.Generator] = None) -> RenderedView:
        """The view from a :meth:`cast` result (colour hits, depth hits)."""
        rgb = self.colour.colour_image(hit_colour)
        clean = self.depth.depth_image(hit_depth)
        measured = self.sensor.bias(clean)  # systematic error first, then the random noise
        if rng is None:
            noisy = measured.copy()
        else:
            # same order of draws as Renderer.shade: depth noise, then colour noise
            noisy = self.depth.noisy_depth(measured, hit_depth, rng)
            rgb = self.colour.noisy_colour(rgb, rng)
        if self._register is not None:
            # a driver's registration: its holes are kept (the reader's gap filling is the reader's)
            clean, noisy = self._register.apply(clean, fill=False), self._register.apply(noisy, fill=False)
        return RenderedView(rgb, clean, noisy)

    def render_sequence(self, walk: Trajectory, times: np.ndarray, seed: int) -> Iterator[RenderedView]:
        """Frames stamped ``times`` on ``walk`` with :func:`frame_rng` noise (frame i gets
        frame_rng(seed, i)), casting the next frame on a worker thread while one is shaded."""
        yield from _prefetched(lambda t: self.cast(walk, t), lambda hits, rng: self.shade(*hits, rng),
                               np.asarray(times, dtype=np.float64), seed)


def _prefetched(cast, shade, items, seed: int) -> Iterator[RenderedView]:
    """``shade(cast(item), frame_rng(seed, i))`` for every item in order, casting the next item's
    rays on a worker thread while the current one is shaded."""
    if len(items) == 0:
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="raycast") as pool:
        pending = pool.submit(cast, items[0])
        for i in range(len(items)):
            hit = pending.result()
            if i + 1 < len(items):
                pending = pool.submit(cast, items[i + 1])
            yield shade(hit, frame_rng(seed, i))


@dataclass(frozen=True)
class SynthResult:
    """What :func:`render_dataset` made: the folder, frame count, camera and timings.

    seconds / frames_per_second cover rendering and writing (not building the scene, which is
    build_seconds).
    """

    out_dir: Path
    scene: str
    seed: int
    layout: str
    n_frames: int
    intrinsics: Intrinsics
    seconds: float
    frames_per_second: float
    build_seconds: float
    sensor: str = "ideal"


def _write_depth_camera(out_dir: Path, layout: str, model: SensorModel, intrinsics: Intrinsics) -> None:
    """intrinsics.json's ``depth_camera`` for a calibrated unregistered sensor (slam.io.registration)."""
    if layout not in ("tum", "generic"):
        raise SlamError(f"sensor {model.name!r}: the reader registers depth for the tum and generic layouts only, "
                        f"not {layout!r}")
    path = out_dir / "intrinsics.json"
    data = json.loads(path.read_text())
    depth = model.depth_intrinsics(intrinsics)
    data["depth_camera"] = {**depth.to_open3d_json(), "T_color_depth": model.registration_extrinsic().tolist()}
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def render_dataset(
    out_dir: Path,
    scene: str = "room",
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    n_frames: Optional[int] = None,
    layout: str = "tum",
    progress: bool = True,
    overwrite: bool = False,
    sensor: str | SensorModel = "ideal",
    stride: int = 1,
    first: int = 0,
) -> SynthResult:
    """Render a synthetic RGB-D sequence with ground truth into ``out_dir`` in ``layout``.

    scene: a name from :data:`slam.synth.SCENES`; seed: layout, textures, walk jitter and sensor
    noise all follow from it; n_frames: the first frames of the walk (None: all of it, see
    ``Scene.n_frames``); layout: see :mod:`slam.io.writers`. Colour and noisy depth are written,
    with the exact poses (T_world_cam) as ground truth, plus ``synth.json`` describing the run.

    sensor: a preset name from :data:`slam.synth.sensor.SENSORS` or a SensorModel. ``ideal``
    (the default) is one perfect camera. For the others the ground truth is the colour camera's
    pose at the colour stamp and the intrinsics written are the colour camera's, whatever the
    depth pixels are (see :mod:`slam.synth.sensor`); synth.json records the model.
    stride: keep every stride-th frame of those (a 30 / stride Hz recording of the same walk;
    cheaper than rendering every frame and dropping some with ``dataset.stride``); first: start
    at this frame of the walk (with n_frames: the frames first .. n_frames - 1), e.g. one stretch
    of a long walk for a short test.
    Raises SlamError for an unknown scene or sensor, ValueError for a bad size, frame count or stride.
    """
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    if first < 0:
        raise ValueError(f"first must be at least 0, got {first}")
    out_dir = Path(out_dir)
    model = get_sensor(sensor)
    intrinsics = camera_intrinsics(width, height)
    start = time.perf_counter()
    built = build_scene(scene, seed)
    trajectory = built.trajectory(n_frames, start_time=SYNTH_START_TIME)
    if stride > 1 or first > 0:
        trajectory = Trajectory(trajectory.timestamps[first::stride], trajectory.poses[first::stride])
        if len(trajectory) == 0:
            raise ValueError(f"first={first} is past the walk's last frame")
    build_seconds = time.perf_counter() - start
    renderer: Renderer | SensorRenderer
    if model.ideal:  # the original single-camera path, unchanged (and one cast per frame)
        renderer = Renderer(built, intrinsics)
        views = renderer.render_sequence(trajectory.poses, seed)
    else:
        # the whole walk, so that depth later than the last frame still interpolates
        walk = built.trajectory(None, start_time=SYNTH_START_TIME)
        renderer = SensorRenderer(built, model, width, height)
        views = renderer.render_sequence(walk, trajectory.timestamps, seed)

    def frames() -> Iterator[Frame]:
        for i, (stamp, view) in enumerate(zip(trajectory.timestamps, views)):
            yield Frame(index=i, timestamp=float(stamp), rgb=view.rgb, depth=view.depth_noisy)

    start = time.perf_counter()
    write_dataset(out_dir, frames(), intrinsics, trajectory.poses, layout=layout, progress=progress,
                  overwrite=overwrite, name=f"{scene}_{seed}")
    seconds = time.perf_counter() - start
    fps = len(trajectory) / seconds if seconds > 0 else float("inf")
    meta = {
        "generator": "slam-app synth",
        "scene": scene,
        "seed": int(seed),
        "description": built.description,
        "layout": layout,
        "n_frames": len(trajectory),
        "rate_hz": 30.0 / stride,
        "intrinsics": intrinsics.to_open3d_json(),
        "depth_noise": asdict(renderer.noise) if renderer.noise is not None else None,
        "rgb_noise_sigma": renderer.rgb_noise,
        "world_frame": "metres, z up, floor at z=0; poses T_world_cam, camera x right, y down, z forward",
        "sensor": model.to_json(intrinsics),
    }
    if model.calibrated:
        _write_depth_camera(out_dir, layout, model, intrinsics)
    atomic_write_text(out_dir / "synth.json", json.dumps(meta, indent=2) + "\n")
    log.info("rendered %d frames of %r (sensor %s) at %dx%d in %.1f s (%.1f frames/s, scene built in %.1f s)",
             len(trajectory), scene, model.name, width, height, seconds, fps, build_seconds)
    return SynthResult(out_dir, scene, int(seed), layout, len(trajectory), intrinsics, seconds, fps, build_seconds,
                       model.name)
