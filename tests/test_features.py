"""Local features: SIFT, RootSIFT and ASIFT on rendered synthetic views (no download)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slam.frontend.features import DESCRIPTOR_DIM, FEATURE_KINDS, extract, root_sift
from slam.synth import Renderer, build_scene, camera_intrinsics, frame_rng


@pytest.fixture(scope="module")
def views() -> dict[str, np.ndarray]:
    """A 320x240 view of the furnished room and a view of it from 2 s later."""
    scene = build_scene("room", 0)
    poses = scene.trajectory(100).poses
    renderer = Renderer(scene, camera_intrinsics(320, 240))
    return {
        "room": renderer.render(poses[0], rng=frame_rng(0, 0)).rgb,
        "later": renderer.render(poses[60], rng=frame_rng(0, 60)).rgb,
    }


def test_rootsift_rows_are_non_negative_unit_vectors_of_the_sift_keypoints(views):
    uv_sift, sift = extract(views["room"], "sift", max_features=800)
    uv_root, root = extract(views["room"], "rootsift", max_features=800)
    assert len(root) > 200
    assert root.dtype == np.float32 and root.shape == (len(uv_root), DESCRIPTOR_DIM)
    assert uv_root.dtype == np.float32 and uv_root.shape == (len(root), 2)
    assert root.min() >= 0
    np.testing.assert_allclose(np.linalg.norm(root, axis=1), 1.0, atol=1e-5)
    # same keypoints as SIFT, descriptors = sqrt(L1-normalised SIFT), as Arandjelovic & Zisserman
    np.testing.assert_array_equal(uv_root, uv_sift)
    expected = np.sqrt(sift / sift.sum(axis=1, keepdims=True))
    np.testing.assert_allclose(root, expected, atol=1e-6)
    np.testing.assert_allclose(root_sift(sift), expected, atol=1e-6)
    # raw SIFT is not unit-norm (OpenCV scales it to ~512): the conversion did something
    assert np.linalg.norm(sift, axis=1).mean() > 10


def test_keypoints_lie_in_the_image_and_extraction_is_deterministic(views):
    image = views["room"]
    uv, desc = extract(image, "rootsift", max_features=500)
    uv2, desc2 = extract(image, "rootsift", max_features=500)
    np.testing.assert_array_equal(uv, uv2)
    np.testing.assert_array_equal(desc, desc2)
    h, w = image.shape[:2]
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] <= w - 1).all()
    assert (uv[:, 1] >= 0).all() and (uv[:, 1] <= h - 1).all()


def test_max_features_keeps_the_strongest(views):
    uv_all, _ = extract(views["room"], "sift", max_features=None)
    uv_50, _ = extract(views["room"], "sift", max_features=50)
    assert len(uv_all) > 200
    assert 0 < len(uv_50) <= 50


def test_mask_limits_where_features_are_found(views):
    image = views["room"]
    mask = np.zeros(image.shape[:2], np.uint8)
    mask[:, :160] = 1
    uv, desc = extract(image, "rootsift", mask=mask)
    assert len(uv) > 50 and len(desc) == len(uv)
    assert uv[:, 0].max() < 165  # SIFT's support may reach a few pixels past the mask edge
    with pytest.raises(ValueError, match="mask shape"):
        extract(image, mask=mask[:100])


def test_downscaled_detection_returns_keypoints_in_input_pixels(views):
    image = views["room"]
    uv_full, _ = extract(image, "sift", max_features=None)
    uv_half, desc_half = extract(image, "sift", max_features=None, scale=0.5)
    assert 30 < len(uv_half) < len(uv_full)
    assert desc_half.shape == (len(uv_half), DESCRIPTOR_DIM)
    # a blob found at half size is found at full size too, at the same input-pixel place
    distance = np.linalg.norm(uv_half[:, None, :] - uv_full[None, :, :], axis=2).min(axis=1)
    assert np.median(distance) < 1.5
    # were the coordinates left at half scale, they would cluster in the top-left quarter
    assert uv_half[:, 0].max() > image.shape[1] * 0.7


@pytest.mark.parametrize("kind", FEATURE_KINDS)
def test_an_image_without_texture_gives_no_features(kind):
    flat = np.full((120, 160, 3), 128, np.uint8)
    uv, desc = extract(flat, kind)
    assert uv.shape == (0, 2) and uv.dtype == np.float32
    assert desc.shape == (0, DESCRIPTOR_DIM) and desc.dtype == np.float32
    assert root_sift(desc).shape == (0, DESCRIPTOR_DIM)


def test_bad_arguments_are_refused(views):
    with pytest.raises(ValueError, match="unknown local feature kind"):
        extract(views["room"], "orb")
    with pytest.raises(ValueError, match="uint8"):
        extract(views["room"].astype(np.float32))
    with pytest.raises(ValueError, match="scale"):
        extract(views["room"], scale=2.0)


def _slanted(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image seen at a strong slant (the plane turned ~75 degrees about the vertical axis:
    a 4x horizontal foreshortening, plus perspective), and the homography that maps it."""
    h, w = image.shape[:2]
    src = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    near, far = 0.0, 0.32  # vertical half-extent shrinks towards the far edge
    dst = np.float32([[w * 0.38, h * near], [w * 0.62, h * far], [w * 0.62, h * (1 - far)], [w * 0.38, h * (1 - near)]])
    H = cv2.getPerspectiveTransform(src, dst)
    return cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)), H


def _consistent_matches(uv_a, desc_a, uv_b, desc_b, H) -> int:
    """Ratio-test matches from a to b that agree with the true homography within 3 px."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return 0
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    good = 0
    for pair in matcher.knnMatch(root_sift(desc_a), root_sift(desc_b), k=2):
        if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance:
            p = H @ np.array([uv_a[pair[0].queryIdx, 0], uv_a[pair[0].queryIdx, 1], 1.0])
            if np.linalg.norm(p[:2] / p[2] - uv_b[pair[0].trainIdx]) < 3.0:
                good += 1
    return good


def test_asift_finds_more_than_sift_on_a_strongly_slanted_view(views):
    frontal = cv2.resize(views["later"], (240, 180), interpolation=cv2.INTER_AREA)
    slanted, H = _slanted(frontal)
    uv_f, sift_f = extract(frontal, "sift", max_features=None)
    uv_s, sift_s = extract(slanted, "sift", max_features=None)
    uv_fa, asift_f = extract(frontal, "asift", max_features=None)
    uv_sa, asift_s = extract(slanted, "asift", max_features=None)
    assert len(uv_sa) > 3 * len(uv_s)
    assert uv_sa.dtype == np.float32 and asift_s.shape == (len(uv_sa), DESCRIPTOR_DIM)
    # not only more keypoints: more correct matches across the slant
    sift_matches = _consistent_matches(uv_f, sift_f, uv_s, sift_s, H)
    asift_matches = _consistent_matches(uv_fa, asift_f, uv_sa, asift_s, H)
    assert asift_matches > max(2 * sift_matches, 20), (sift_matches, asift_matches)


def test_asift_cap_and_downscale(views):
    image = views["room"]
    uv, desc = extract(image, "asift", max_features=300, scale=0.5)
    assert len(uv) == 300 and desc.shape == (300, DESCRIPTOR_DIM)
    h, w = image.shape[:2]
    assert uv[:, 0].max() > w * 0.6 and uv[:, 0].max() <= w - 0.5 and uv[:, 1].max() <= h - 0.5


def test_spread_cap_covers_more_of_the_image_than_the_strongest(views):
    # A cap by response alone can pile into the most textured corner; spread takes the
    # strongest of every 8x8 cell first. Same count, same detector, more cells occupied.
    image = views["room"]
    h, w = image.shape[:2]

    def cells(uv):
        return len({(int(v * 8 / h), int(u * 8 / w)) for u, v in uv})

    strongest, _ = extract(image, "sift", max_features=40)
    spread, _ = extract(image, "sift", max_features=40, spread=True)
    assert len(strongest) == len(spread) == 40
    assert cells(spread) > cells(strongest) + 5, (cells(spread), cells(strongest))
