"""Local features of a keyframe image: SIFT, RootSIFT and ASIFT.

- ``sift``: OpenCV SIFT (Lowe 2004), 128-D descriptors as OpenCV returns them (float32,
  L2-normalised then clipped and scaled to bytes' range, so rows have a norm of ~512).
- ``rootsift``: SIFT descriptors mapped to the square root of their L1-normalised values
  (Arandjelovic & Zisserman 2012, "Three things everyone should know to improve object
  retrieval"): non-negative rows of unit L2 norm, whose Euclidean distance / dot product compare
  them with the Hellinger kernel. Used for the vocabularies and for matching.
- ``asift``: affine-invariant SIFT (Morel & Yu 2009) through ``cv2.AffineFeature``: SIFT run on
  simulated tilts and rotations of the image, so that strongly slanted views still match.
  About 0.3 s per 320x240 image and 1.2 s per 640x480 (tens of thousands of keypoints): meant
  for loop verification of a few candidate keyframes, not for every keyframe; ``scale`` runs it
  on a downscaled copy. Its descriptors are plain SIFT; :func:`root_sift` converts them.

Keypoints are always returned in pixel coordinates of the image passed in (OpenCV convention:
the centre of the top-left pixel is (0, 0)), whatever ``scale`` was used to detect them. An
image without texture yields N = 0: arrays of shape (0, 2) and (0, 128).
"""

from __future__ import annotations

import logging
from typing import Optional

import cv2
import numpy as np

log = logging.getLogger(__name__)

DESCRIPTOR_DIM = 128
FEATURE_KINDS = ("rootsift", "sift", "asift")
"""The ``kind`` names :func:`extract` accepts."""


def root_sift(descriptors: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """RootSIFT of SIFT descriptors (N, 128): sqrt of the L1-normalised rows, float32.

    SIFT values are non-negative, so every output row is non-negative with unit L2 norm (an
    all-zero row, which SIFT does not produce, stays zero).
    """
    desc = np.asarray(descriptors, dtype=np.float32).reshape(-1, DESCRIPTOR_DIM)
    l1 = np.abs(desc).sum(axis=1, keepdims=True)
    return np.sqrt(np.abs(desc) / np.maximum(l1, eps)).astype(np.float32)


def extract(
    rgb: np.ndarray,
    kind: str = "rootsift",
    max_features: Optional[int] = 1000,
    mask: Optional[np.ndarray] = None,
    scale: float = 1.0,
    spread: bool = False,
    max_tilt: int = 5,
    rotate_step: float = 72.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Detect and describe local features of one image.

    rgb: HxWx3 uint8 RGB (or HxW uint8 grey); kind: one of :data:`FEATURE_KINDS`;
    max_features: keep at most this many, the strongest by detector response (for ``asift``
    the cap applies to the union over all simulated views); None or 0 keeps all;
    mask: HxW, nonzero where features may be detected (None = everywhere);
    scale: detect on the image resized by this factor (0.5 halves width and height; ASIFT at
    0.5 is ~4x faster), keypoints are mapped back to the input's pixel coordinates;
    spread: apply the cap over a grid of cells (the strongest of every cell first, then the
    second of every cell, ...) rather than over the whole image, so that one textured corner
    does not take the whole budget;
    max_tilt, rotate_step: ``asift``'s simulated views (OpenCV ``AffineFeature``): tilts up to
    sqrt(2)^max_tilt (5: up to 5.7, 80 degrees off the image plane's normal, as in the paper;
    2: up to 2, 60 degrees, about a third of the cost), in-plane rotations every
    rotate_step / tilt degrees.

    Returns (keypoints (N, 2) float32 pixel coordinates (u, v) in the input image,
    descriptors (N, 128) float32: RootSIFT for ``rootsift``, SIFT for ``sift`` and ``asift``).
    Deterministic for a given image.
    """
    if kind not in FEATURE_KINDS:
        raise ValueError(f"unknown local feature kind {kind!r}; choose one of: {', '.join(FEATURE_KINDS)}")
    if not 0 < scale <= 1:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    gray = _gray(rgb)
    detect_mask = None if mask is None else (np.asarray(mask) != 0).astype(np.uint8) * 255
    if detect_mask is not None and detect_mask.shape != gray.shape:
        raise ValueError(f"mask shape {detect_mask.shape} differs from the image's {gray.shape}")
    if scale != 1:
        size = (max(1, int(round(gray.shape[1] * scale))), max(1, int(round(gray.shape[0] * scale))))
        gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        if detect_mask is not None:
            detect_mask = cv2.resize(detect_mask, size, interpolation=cv2.INTER_NEAREST)
    cap = int(max_features) if max_features else 0
    if kind == "asift":
        # No per-view cap: every simulated view is a full SIFT run; the union is capped below.
        detector = cv2.AffineFeature.create(cv2.SIFT_create(), maxTilt=int(max_tilt), rotateStepBase=float(rotate_step))
    else:
        detector = cv2.SIFT_create(nfeatures=0 if spread else cap)  # spread caps below
    keypoints, descriptors = detector.detectAndCompute(gray, detect_mask)
    if descriptors is None or len(keypoints) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_DIM), np.float32)
    uv = np.array([kp.pt for kp in keypoints], dtype=np.float32).reshape(-1, 2)
    descriptors = np.asarray(descriptors, dtype=np.float32).reshape(-1, DESCRIPTOR_DIM)
    if cap and len(uv) > cap:
        # SIFT's own cap keeps ties at the threshold, and ASIFT has none: keep the strongest.
        response = np.array([kp.response for kp in keypoints], dtype=np.float64)
        order = np.argsort(-response, kind="stable")
        if spread:
            order = order[np.argsort(_rank_in_cell(uv[order], gray.shape), kind="stable")]
        keep = np.sort(order[:cap])
        uv, descriptors = uv[keep], descriptors[keep]
    if scale != 1:
        uv = ((uv + 0.5) / scale - 0.5).astype(np.float32)  # pixel-centre convention
    if kind == "rootsift":
        descriptors = root_sift(descriptors)
    return uv, descriptors


def _rank_in_cell(uv: np.ndarray, shape: tuple, cells: int = 8) -> np.ndarray:
    """Rank of each keypoint (given strongest first) within its cell of a ``cells`` x ``cells``
    grid over an image of ``shape``: 0 for the first of its cell, 1 for the second, ..."""
    h, w = shape[:2]
    cell = (np.minimum((uv[:, 1] * cells / h).astype(int), cells - 1) * cells
            + np.minimum((uv[:, 0] * cells / w).astype(int), cells - 1))
    # A stable sort by cell keeps the strength order inside each cell; a keypoint's rank is its
    # place after the first of its cell.
    by_cell = np.argsort(cell, kind="stable")
    sorted_cells = cell[by_cell]
    first_of_cell = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
    group_start = np.repeat(first_of_cell, np.diff(np.r_[first_of_cell, len(cell)]))
    rank = np.empty(len(uv), int)
    rank[by_cell] = np.arange(len(uv)) - group_start
    return rank


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    raise ValueError(f"expected an HxWx3 RGB or HxW grey image, got shape {image.shape}")
