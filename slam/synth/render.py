"""CPU RGB-D rendering of a synthetic scene with Open3D's RaycastingScene, and whole datasets.

One ray per pixel through the pixel centre (OpenCV pinhole, no distortion). Ray directions
have camera-z component 1, so the ray parameter of a hit *is* the z-depth that an RGB-D camera
reports. Colour comes from the scene's baked texture atlas: the hit's barycentric coordinates
give metric texture coordinates, sampled bilinearly (``cv2.remap``) and clamped to the hit
surface's own texture. Depth is rendered registered to the colour camera, in the same metric
world frame as the ground-truth poses.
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

from slam.io.writers import write_dataset, write_text_atomic
from slam.synth.noise import KinectNoise, NoiseBank, colour_noise
from slam.synth.scenes import Scene, build_scene
from slam.types import Frame, Intrinsics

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
        the world ray directions (camera-z component 1)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        m = np.zeros((6, 4), np.float32)
        m[:3, 3] = T[:3, 3]
        m[3:, :3] = T[:3, :3]
        rays = cv2.transform(self._pixels, m).reshape(-1, 6)
        out = self.scene.raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays))
        result = {k: v.numpy() for k, v in out.items()}
        result["directions"] = rays[:, 3:]
        return result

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
        h, w = self.intrinsics.height, self.intrinsics.width
        t = hit["t_hit"]
        found = np.isfinite(t)
        prim = np.where(found, hit["primitive_ids"], self._miss)
        bary = hit["primitive_uvs"]
        p = self.scene.tri_params[prim]
        b1, b2 = bary[:, 0], bary[:, 1]
        map_x = np.clip(p[:, 0] + b1 * p[:, 2] + b2 * p[:, 4], p[:, 6], p[:, 7]).reshape(h, w)
        map_y = np.clip(p[:, 1] + b1 * p[:, 3] + b2 * p[:, 5], p[:, 8], p[:, 9]).reshape(h, w)
        rgb = cv2.remap(self.scene.atlas.image, map_x, map_y, cv2.INTER_LINEAR)
        depth = np.where(found, t, np.float32(0.0)).astype(np.float32).reshape(h, w)
        if rng is None:
            return RenderedView(rgb, depth, depth.copy())
        if self.noise is not None:
            normals = self.scene.tri_normals[prim]
            cos = np.abs(np.einsum("ij,ij->i", normals, hit["directions"])) * self._inv_len
            noisy = self.noise.apply(depth, cos.reshape(h, w), rng, gaussian=self._depth_bank.sample(rng))
        else:
            noisy = depth.copy()
        rgb = colour_noise(rgb, rng, self.rgb_noise, gaussian=self._rgb_bank.sample(rng))
        return RenderedView(rgb, depth, noisy)

    def render_sequence(self, poses: np.ndarray, seed: int) -> Iterator[RenderedView]:
        """Render poses (N, 4, 4) in order with :func:`frame_rng` noise, casting each next frame's
        rays on a worker thread while the current frame is shaded."""
        if len(poses) == 0:
            return
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="raycast") as pool:
            pending = pool.submit(self.cast, poses[0])
            for i in range(len(poses)):
                hit = pending.result()
                if i + 1 < len(poses):
                    pending = pool.submit(self.cast, poses[i + 1])
                yield self.shade(hit, frame_rng(seed, i))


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
) -> SynthResult:
    """Render a synthetic RGB-D sequence with ground truth into ``out_dir`` in ``layout``.

    scene: a name from :data:`slam.synth.SCENES`; seed: layout, textures, walk jitter and sensor
    noise all follow from it; n_frames: the first frames of the walk (None: all of it, see
    ``Scene.n_frames``); layout: see :mod:`slam.io.writers`. Colour and noisy depth are written,
    with the exact poses (T_world_cam) as ground truth, plus ``synth.json`` describing the run.
    Raises SlamError for an unknown scene, ValueError for a bad size or frame count.
    """
    out_dir = Path(out_dir)
    intrinsics = camera_intrinsics(width, height)
    start = time.perf_counter()
    built = build_scene(scene, seed)
    trajectory = built.trajectory(n_frames, start_time=SYNTH_START_TIME)
    build_seconds = time.perf_counter() - start
    renderer = Renderer(built, intrinsics)

    def frames() -> Iterator[Frame]:
        views = renderer.render_sequence(trajectory.poses, seed)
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
        "rate_hz": 30.0,
        "intrinsics": intrinsics.to_open3d_json(),
        "depth_noise": asdict(renderer.noise) if renderer.noise is not None else None,
        "rgb_noise_sigma": renderer.rgb_noise,
        "world_frame": "metres, z up, floor at z=0; poses T_world_cam, camera x right, y down, z forward",
    }
    write_text_atomic(out_dir / "synth.json", json.dumps(meta, indent=2) + "\n")
    log.info("rendered %d frames of %r at %dx%d in %.1f s (%.1f frames/s, scene built in %.1f s)",
             len(trajectory), scene, width, height, seconds, fps, build_seconds)
    return SynthResult(out_dir, scene, int(seed), layout, len(trajectory), intrinsics, seconds, fps, build_seconds)
