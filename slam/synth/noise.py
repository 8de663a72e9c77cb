"""Sensor models: a Kinect-v1-like depth camera and mild colour-camera noise.

The depth model follows what is measured on structured-light sensors (Khoshelham & Elberink
2012; Nguyen, Izadi & Lovell 2012):

- axial noise with standard deviation ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` metres;
- disparity quantisation: depth comes from a disparity ``d = b f / z`` measured in 1/8 pixel
  steps (b = 7.5 cm, f = 525 px), so the depth step grows with z^2 (about 3 cm at 3 m);
- holes: no depth outside 0.4..6 m, on surfaces seen at grazing angles (beyond ~75 degrees,
  certainly beyond 85), along depth discontinuities, in a few random dropout blobs (specular
  or dark patches) and at scattered single pixels.

Depth is z-depth in metres in the frame of the camera that measures it (no distortion), 0 =
invalid: the colour camera for the ideal sensor, the depth camera otherwise (see
:mod:`slam.synth.sensor`, which also adds systematic bias before this noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class KinectNoise:
    """Parameters of :func:`apply`; the defaults mimic a Kinect v1 at 640x480."""

    min_depth: float = 0.4
    max_depth: float = 6.0
    sigma_base: float = 0.0012
    sigma_quadratic: float = 0.0019
    baseline_focal: float = 0.075 * 525.0  # metres x pixels
    disparity_step: float = 1.0 / 8.0  # pixels
    grazing_start_deg: float = 75.0
    grazing_end_deg: float = 85.0
    edge_relative_jump: float = 0.04
    edge_absolute_jump: float = 0.02
    blobs_per_frame: float = 3.0
    blob_radius_px: tuple[float, float] = (4.0, 18.0)  # at 640 px width
    pixel_dropout: float = 0.003

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Axial noise standard deviation (metres) at depth z (metres)."""
        return self.sigma_base + self.sigma_quadratic * (z - 0.4) ** 2

    def apply(self, depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator,
              gaussian: np.ndarray | None = None) -> np.ndarray:
        """Noisy depth (HxW float32 metres, 0 = hole) from clean z-depth and |cos| of the angle
        between each viewing ray and the surface normal (HxW, 0 where nothing was hit).

        gaussian: optional HxW float32 standard-normal samples to use (the renderer passes a
        random window of a precomputed bank, which is much cheaper than drawing them anew).
        """
        z = depth.astype(np.float32, copy=False)
        h, w = z.shape
        valid = (z >= self.min_depth) & (z <= self.max_depth)
        if gaussian is None:
            gaussian = rng.standard_normal((h, w), dtype=np.float32)
        noisy = z + gaussian * self.sigma(z).astype(np.float32)
        disparity = np.float32(self.baseline_focal) / np.maximum(noisy, np.float32(1e-3))
        step = np.float32(self.disparity_step)
        disparity = np.maximum(np.round(disparity / step), 1.0) * step
        noisy = np.float32(self.baseline_focal) / disparity

        # grazing angles: dropout probability ramps from 0 to 1 between the two angles
        c0, c1 = np.cos(np.radians(self.grazing_start_deg)), np.cos(np.radians(self.grazing_end_deg))
        p_hole = np.clip((np.float32(c0) - cos_incidence) * np.float32(1.0 / (c0 - c1)), self.pixel_dropout, 1.0)
        holes = rng.random((h, w), dtype=np.float32) < p_hole

        # depth discontinuities: the sensor cannot match the pattern across an occluding edge
        kernel = np.ones((3, 3), np.uint8)
        hi = cv2.dilate(np.where(valid, z, 0).astype(np.float32), kernel)
        lo = cv2.erode(np.where(valid, z, 1e3).astype(np.float32), kernel)
        holes |= (hi - lo) > (self.edge_relative_jump * z + self.edge_absolute_jump)

        n_blobs = int(rng.poisson(self.blobs_per_frame))
        if n_blobs:
            blobs = np.zeros((h, w), np.uint8)
            scale = w / 640.0
            for _ in range(n_blobs):
                cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
                r = rng.uniform(*self.blob_radius_px) * scale
                axes = (max(1, int(r)), max(1, int(r * rng.uniform(0.4, 1.0))))
                cv2.ellipse(blobs, (cx, cy), axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            holes |= blobs.astype(bool)

        ok = valid & ~holes & (noisy >= self.min_depth) & (noisy <= self.max_depth)
        return np.where(ok, noisy, np.float32(0.0)).astype(np.float32)


class NoiseBank:
    """Precomputed standard-normal noise; each frame takes a random window of it.

    Drawing fresh Gaussian noise for every pixel of every frame costs more than rendering the
    colour image; a random window (offset and flips chosen by the frame's generator) of a bank
    somewhat larger than the image is statistically the same per frame.
    """

    def __init__(self, shape: tuple[int, ...], margin: int = 64, seed: int = 0) -> None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, 5_333]))
        self.shape, self.margin = tuple(shape), margin
        self._bank = rng.standard_normal((shape[0] + margin, shape[1] + margin, *shape[2:]), dtype=np.float32)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        dy, dx = (int(v) for v in rng.integers(0, self.margin + 1, 2))
        window = self._bank[dy : dy + self.shape[0], dx : dx + self.shape[1]]
        flip = int(rng.integers(4))
        if flip & 1:
            window = window[::-1]
        if flip & 2:
            window = window[:, ::-1]
        return window


def colour_noise(rgb: np.ndarray, rng: np.random.Generator, sigma: float = 2.0,
                 gaussian: np.ndarray | None = None) -> np.ndarray:
    """uint8 RGB plus Gaussian sensor noise of ``sigma`` grey levels (0 = unchanged).

    gaussian: optional standard-normal samples of rgb's shape (see :class:`NoiseBank`).
    """
    if sigma <= 0:
        return rgb
    if gaussian is None:
        gaussian = rng.standard_normal(rgb.shape, dtype=np.float32)
    noise = (gaussian * np.float32(sigma)).astype(np.int16)
    return np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)
