"""Tracking on real TUM frames and on broken input: it must track, detect failure, and never
chain a failed step silently."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from slam.config import DatasetConfig, TrackingConfig
from slam.eval.metrics import absolute_trajectory_error, relative_pose_error
from slam.frontend.tracking import track_dataset
from slam.io import open_dataset
from slam.types import Trajectory


class EditedDataset:
    """A dataset whose frames pass through ``edit(k, frame) -> frame`` (for broken input)."""

    def __init__(self, base, edit=lambda k, f: f, order=None):
        self.base, self.edit = base, edit
        self.order = list(range(len(base))) if order is None else order
        self.intrinsics, self.rate_hz = base.intrinsics, base.rate_hz
        self.timestamps = base.timestamps[self.order]

    def __len__(self):
        return len(self.order)

    def __iter__(self):
        for k, i in enumerate(self.order):
            frame = self.base[i]
            yield self.edit(k, replace(frame, index=k, timestamp=float(self.timestamps[k])))


@pytest.fixture(scope="module")
def rpy60(data_dir):
    return open_dataset(data_dir / "tum_fr1_rpy", DatasetConfig(last=59))


def _ate(output, ds, order=None):
    order = list(range(len(ds))) if order is None else order
    gt = Trajectory(ds.timestamps[order], ds.frame_poses[order])
    keep = ~np.isnan(gt.poses[:, 0, 0])
    gt = Trajectory(gt.timestamps[keep], gt.poses[keep])
    return absolute_trajectory_error(Trajectory(output.timestamps, output.frame_poses), gt).stats


def _rotation_rpe(poses, output, ds, frames: int = 10) -> float:
    """RMS rotation error (deg) over pairs ``frames`` apart of ``poses`` at ``output``'s stamps."""
    gt = Trajectory(ds.timestamps, ds.frame_poses)
    return relative_pose_error(Trajectory(output.timestamps, poses), gt, frames, "frames").rotation_deg.rmse


@pytest.fixture(scope="module")
def rpy60_tracked(rpy60):
    return track_dataset(rpy60, TrackingConfig())


def test_tracks_fast_rotations_of_fr1_rpy(rpy60, rpy60_tracked):
    out = rpy60_tracked
    assert out.lost_frames == 0 and out.segments == 1
    # The first 4 s of fr1_rpy turn up to 10 degrees per frame on the spot: rotation is what
    # this segment measures. The 10-frame rotation error must be a small fraction of that of a
    # camera that never turns (3.7 deg against 38.8 deg measured).
    still, moving = _rotation_rpe(np.tile(np.eye(4), (len(out.timestamps), 1, 1)), out, rpy60), \
        _rotation_rpe(out.frame_poses, out, rpy60)
    assert still > 30.0
    assert moving < 0.15 * still, (moving, still)
    # Translation is not measurable here: the camera moves 0.039 m (RMS about its mean), and
    # the tracked ATE, 0.038 m, is that of no translation at all (0.039 m). Rendered walks bound
    # it (test_pipeline.py); this only checks that it does not run away.
    assert _ate(out, rpy60).rmse < 0.06
    assert 5 <= len(out.keyframes) <= 40
    assert out.keyframes[0].frame_index == 0
    assert all(l.kind == "odometry" for l in out.links)
    # Information matrices are symmetric and positive semi-definite.
    for link in out.links:
        assert np.allclose(link.information, link.information.T, atol=1e-6 * np.abs(link.information).max())
        assert np.linalg.eigvalsh(link.information).min() > -1e-6 * np.abs(link.information).max()


def test_keyframes_follow_the_motion_policy(rpy60_tracked):
    cfg = TrackingConfig()
    kfs = rpy60_tracked.keyframes
    for a, b in zip(kfs, kfs[1:]):
        gap = b.frame_index - a.frame_index
        assert 1 <= gap <= cfg.keyframe_max_gap
        assert b.rgb.shape[:2] == (240, 320) and b.depth.dtype == np.float32
    assert all(rpy60_tracked.frame_keyframe[kf.frame_index] == kf.id for kf in kfs)


def test_zero_depth_frames_are_lost_not_chained(rpy60):
    broken = {20, 21}
    ds = EditedDataset(rpy60, lambda k, f: replace(f, depth=np.zeros_like(f.depth)) if k in broken else f)
    out = track_dataset(ds, TrackingConfig())
    # Localised by features from the last good frame, but never fused nor used as a reference.
    assert [out.statuses[k] for k in sorted(broken)] == ["no_depth", "no_depth"]
    assert out.segments == 1  # two bad frames are bridged, not a new segment
    assert all(s in ("first", "dense", "degenerate", "features") for k, s in enumerate(out.statuses)
               if k not in broken)
    assert _ate(out, rpy60).rmse < 0.05
    assert _rotation_rpe(out.frame_poses, out, rpy60) < 6.0   # 3.7 deg without the broken frames
    # No keyframe is anchored on a predicted pose.
    assert not any(kf.frame_index in broken for kf in out.keyframes)


def test_long_failure_starts_a_new_segment_with_a_weak_link(rpy60):
    broken = set(range(25, 33))
    ds = EditedDataset(rpy60, lambda k, f: replace(f, depth=np.zeros_like(f.depth), rgb=np.zeros_like(f.rgb)) if k in broken else f)
    out = track_dataset(ds, TrackingConfig(max_lost_frames=3))
    assert "new_segment" in out.statuses
    assert out.segments >= 2
    kinds = [l.kind for l in out.links]
    assert "segment_link" in kinds
    link = out.links[kinds.index("segment_link")]
    assert np.all(link.information == 0)  # a guess carries no information of its own
    # The new segment really tracks again (a fresh Open3D model must get frame ids from 0).
    start = out.statuses.index("new_segment")
    assert all(s in ("dense", "degenerate") for s in out.statuses[start + 1 : start + 4]), out.statuses[start:]


def test_repeated_frame_is_tracked_as_no_motion(rpy60):
    order = list(range(30)) + [29] + list(range(30, 40))
    ds = EditedDataset(rpy60, order=order)
    ds.timestamps = np.concatenate([rpy60.timestamps[:30], [rpy60.timestamps[29] + 0.03], rpy60.timestamps[30:40] + 0.03])
    out = track_dataset(ds, TrackingConfig())
    step = np.linalg.inv(out.frame_poses[29]) @ out.frame_poses[30]
    assert np.linalg.norm(step[:3, 3]) < 0.01
    assert out.lost_frames == 0


class WallClip:
    """The camera slides sideways along one textured wall 1 m ahead (nothing else in view):
    point-to-plane alignment cannot see the slide. In memory, 160x120, 30 Hz, ground truth."""

    def __init__(self, n: int = 40, step_m: float = 0.01, width: int = 160, height: int = 120):
        from slam.types import Intrinsics

        rng = np.random.default_rng(3)
        self.intrinsics = Intrinsics(width, height, 130.0, 130.0, (width - 1) / 2, (height - 1) / 2)
        self.rate_hz = 30.0
        self.timestamps = np.arange(n) / self.rate_hz
        # A texture over 2 m x 1.5 m of wall at 2 mm a texel: blobs of several sizes.
        texture = np.zeros((750, 1000), np.float32)
        for size in (5, 15, 45):
            noise = rng.random((750 // size + 2, 1000 // size + 2)).astype(np.float32)
            texture += cv2.resize(noise, (1000, 750), interpolation=cv2.INTER_CUBIC)[:750, :1000]
        self.texture = cv2.normalize(texture, None, 20, 235, cv2.NORM_MINMAX)
        self.poses = np.repeat(np.eye(4)[None], n, axis=0)
        self.poses[:, 0, 3] = step_m * np.arange(n)
        self.depth_m = 1.0

    def __len__(self):
        return len(self.timestamps)

    def __iter__(self):
        from slam.types import Frame

        k = self.intrinsics
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        for i, pose in enumerate(self.poses):
            x = (u - k.cx) / k.fx * self.depth_m + pose[0, 3]
            y = (v - k.cy) / k.fy * self.depth_m
            map_x = ((x + 0.6) / 0.002).astype(np.float32)
            map_y = ((y + 0.6) / 0.002).astype(np.float32)
            gray = cv2.remap(self.texture, map_x, map_y, cv2.INTER_LINEAR)
            rgb = np.repeat(gray[..., None], 3, axis=2).astype(np.uint8)
            # Kinect-like noise (2 mm at 1 m), so the plane is nearly, not exactly, singular.
            noise = np.random.default_rng(100 + i).normal(0, 0.002, (k.height, k.width))
            depth = (self.depth_m + noise).astype(np.float32)
            yield Frame(index=i, timestamp=float(self.timestamps[i]), rgb=rgb, depth=depth)


def test_sliding_along_a_single_wall_is_taken_from_the_features_not_silently_lost():
    from slam.config import SlamConfig
    from slam.pipeline import prepare

    prepare(SlamConfig())  # one Open3D thread, as a run has
    clip = WallClip()
    out = track_dataset(clip, TrackingConfig(scale=1.0, keyframe_scale=1.0))
    # Point-to-plane alone sees no motion in front of a plane: the slide comes from the guess,
    # for the weak directions ("degenerate") or whole where the dense step fails ("features").
    assert out.counts.get("degenerate", 0) >= 5, out.counts
    assert out.counts["degenerate"] + out.counts.get("features", 0) == len(clip) - 1, out.counts
    assert out.lost_frames == 0, out.counts
    travelled = out.frame_poses[-1][:3, 3] - out.frame_poses[0][:3, 3]
    truth = clip.poses[-1][:3, 3] - clip.poses[0][:3, 3]
    # Within 10 % of the 39 cm slide (measured: 2.8 cm); dense alone would report none of it.
    assert np.linalg.norm(travelled - truth) < 0.04, (travelled, truth)


def test_an_anchored_guess_does_not_drift_going_back_and_forth_along_a_wall():
    # Along a wall the weak directions come from the guess. Chained frame to frame, its error
    # grows with every frame; from PnP against one anchor frame it stays that of the anchor while
    # the same corners stay in view. 4 swings of 30 cm in 6 s: measured 4.3 cm chained, 1.9 cm
    # anchored at the end (2.6 cm and 1.8 cm after 3 s).
    from slam.config import SlamConfig
    from slam.pipeline import prepare

    prepare(SlamConfig())
    clip = WallClip(n=180)
    clip.poses[:, 0, 3] = 0.15 * np.sin(2 * np.pi * np.arange(len(clip)) / 45.0)
    final = {}
    for anchored in (False, True):
        out = track_dataset(clip, TrackingConfig(scale=1.0, keyframe_scale=1.0, guess_anchor=anchored))
        assert out.counts.get("degenerate", 0) >= 0.9 * len(clip) and out.lost_frames == 0, out.counts
        moved = out.frame_poses[:, :3, 3] - out.frame_poses[0, :3, 3]
        final[anchored] = float(np.linalg.norm(moved[-1] - (clip.poses[-1, :3, 3] - clip.poses[0, :3, 3])))
    assert final[True] < 0.03 and final[True] < 0.6 * final[False], final


def test_a_single_wall_without_a_feature_guess_is_reported_lost():
    from slam.config import SlamConfig
    from slam.pipeline import prepare

    prepare(SlamConfig())
    clip = WallClip(n=12)
    # The dense step alone (no relocalisation, which registers by features: below).
    out = track_dataset(clip, TrackingConfig(scale=1.0, keyframe_scale=1.0, features=0, relocalise=False))
    # Nothing can tell the slide: the frames are lost, not slid along the wall. (One frame in
    # this clip is accepted after the model is raycast at the prediction: the cast's edge gives
    # it normals the wall has not; every accepted pose is checked against the truth.)
    assert "degenerate" not in out.statuses
    assert out.lost_frames >= len(clip) - 2, out.statuses
    for k, status in enumerate(out.statuses):
        if status == "dense_only":
            assert np.linalg.norm(out.frame_poses[k][:3, 3] - clip.poses[k][:3, 3]) < 0.05
    # Relocalisation places them by the wall's texture instead, through the verifier. Known
    # weakness, measured: its coloured ICP slides along the wall (depth cannot pin it and the
    # 160x120 texture barely does), 0.2-0.6 cm a 1 cm step, 3.0 cm off by the last frame.
    out = track_dataset(clip, TrackingConfig(scale=1.0, keyframe_scale=1.0, features=0))
    assert out.lost_frames == 0 and out.counts.get("relocalised") == len(clip) - 1, out.counts
    errors = np.linalg.norm(out.frame_poses[:, :3, 3] - clip.poses[:, :3, 3], axis=1)
    assert errors.max() < 0.05, errors


def test_degenerate_directions_of_a_plane_and_of_a_corner():
    from slam.frontend.tracking import point_to_plane_information, weak_direction_projector

    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, 500), rng.uniform(-1, 1, 500), np.ones(500)])
    normals = np.tile([0.0, 0.0, -1.0], (500, 1))
    P = weak_direction_projector(point_to_plane_information(wall, normals), 0.01)
    # A plane pins the translation along its normal; it leaves the two slides.
    assert P is not None and np.isclose(np.trace(P), 5.0)  # 2 slides + the 3 rotations
    assert np.allclose(P @ [0, 0, 0, 1, 0, 0], [0, 0, 0, 1, 0, 0], atol=1e-6)  # x slide is weak
    assert np.allclose(P @ [0, 0, 0, 0, 0, 1], 0, atol=1e-6)  # the normal's translation is not
    assert np.allclose(P @ [1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0], atol=1e-6)  # rotations: the guess's
    # Three perpendicular walls pin everything.
    pts, nrm = [], []
    for axis in range(3):
        p = rng.uniform(-1, 1, (500, 3))
        p[:, axis] = 1.0
        n = np.zeros((500, 3))
        n[:, axis] = -1.0
        pts.append(p)
        nrm.append(n)
    info = point_to_plane_information(np.vstack(pts), np.vstack(nrm))
    assert weak_direction_projector(info, 0.01) is None


def test_two_runs_give_the_same_trajectory(rpy60):
    from slam.config import SlamConfig
    from slam.pipeline import prepare

    prepare(SlamConfig())  # the product's default: Open3D on one thread, seeded
    first = track_dataset(rpy60, TrackingConfig())
    second = track_dataset(rpy60, TrackingConfig())
    assert np.array_equal(first.frame_poses, second.frame_poses)
    assert first.statuses == second.statuses


def test_the_dense_step_under_open3ds_huber_delta_prints_no_warning(rpy60, capfd):
    """The default correspondence cut-off (3.5 cm) is below Open3D's 5 cm Huber delta: the loss is
    least squares within it, and Open3D's warning about that is not shown to the user."""
    assert TrackingConfig().odometry_distance < 0.05
    capfd.readouterr()
    out = track_dataset(EditedDataset(rpy60, order=[0, 1, 2]), TrackingConfig())
    printed = "".join(capfd.readouterr())
    assert out.lost_frames == 0
    assert "Huber" not in printed and "WARNING" not in printed, printed


def test_a_turn_taken_from_the_guess_keeps_the_corridor_walls_fitted():
    """In a corridor (walls at x = +-1 m, floor at y = 1 m, seen 1-5 m ahead) the slide along z
    and the rotation come from the feature guess. Turned about the keyframe's origin, the walls
    ahead swing sideways; the coupling re-solves the pinned x, y for the guess's turn: the
    point-to-plane cost of the correction is then the least any x, y gives, lower than without it,
    and the cap bounds how far the position moves for it."""
    from slam.frontend.tracking import (point_to_plane_information, remap_weak_directions,
                                        strong_translation_coupling, weak_direction_projector)

    rng = np.random.default_rng(0)
    z = rng.uniform(1.0, 5.0, 600)
    side = rng.uniform(-0.8, 0.8, 600)
    points = np.vstack([np.column_stack([-np.ones(200), side[:200], z[:200]]),
                        np.column_stack([np.ones(200), side[200:400], z[200:400]]),
                        np.column_stack([side[400:] * 1.2, np.ones(200), z[400:]])])
    normals = np.vstack([np.tile([1.0, 0, 0], (200, 1)), np.tile([-1.0, 0, 0], (200, 1)),
                         np.tile([0, -1.0, 0], (200, 1))])
    information = point_to_plane_information(points, normals)
    projector = weak_direction_projector(information, 0.02)
    coupling = strong_translation_coupling(information, 0.02)
    assert projector is not None and np.isclose(np.trace(projector[3:, 3:]), 1.0)  # the slide along z

    dense = np.eye(4)
    dense[:3, 3] = [0.01, -0.005, 0.20]
    guess = np.eye(4)
    guess[:3, :3] = cv2.Rodrigues(np.radians([0.5, 2.0, 0.3]).reshape(3, 1))[0]
    guess[:3, 3] = [0.01, -0.005, 0.28]

    def cost(T: np.ndarray) -> float:  # linearised point-to-plane cost of the correction T @ inv(dense)
        E = T @ np.linalg.inv(dense)
        xi = np.concatenate([cv2.Rodrigues(E[:3, :3])[0][:, 0], E[:3, 3]])
        return float(xi @ information @ xi)

    plain = remap_weak_directions(dense, guess, projector)
    coupled = remap_weak_directions(dense, guess, projector, coupling, max_coupling_m=1.0)
    np.testing.assert_allclose(coupled[:3, :3], plain[:3, :3], atol=1e-12)  # the same turn
    assert coupled[2, 3] == pytest.approx(plain[2, 3], abs=1e-9)  # the same slide
    assert cost(coupled) < 0.5 * cost(plain)
    # no other x, y does better (a coarse search around the coupled position)
    for dx in (-0.004, 0.0, 0.004):
        for dy in (-0.004, 0.0, 0.004):
            other = coupled.copy()
            other[:2, 3] += [dx, dy]
            assert cost(other) >= cost(coupled) - 1e-9
    shift = np.linalg.norm(coupled[:3, 3] - plain[:3, 3])
    assert shift > 0.02  # 2 degrees of yaw swing walls 3 m ahead by ~10 cm
    capped = remap_weak_directions(dense, guess, projector, coupling, max_coupling_m=0.01)
    assert np.linalg.norm(capped[:3, 3] - plain[:3, 3]) == pytest.approx(0.01, abs=1e-6)
    # without a turn there is nothing to follow
    straight = guess.copy()
    straight[:3, :3] = np.eye(3)
    np.testing.assert_allclose(remap_weak_directions(dense, straight, projector, coupling, 1.0),
                               remap_weak_directions(dense, straight, projector), atol=1e-12)


def test_a_dense_step_that_leaves_the_guess_on_a_degenerate_frame_can_be_refused(monkeypatch):
    """On a degenerate frame the dense step's strong directions are kept. When they jump (here 5 cm
    towards the wall on frame 10, injected into the dense result), the default agreement of 10 cm
    keeps the jump; with ``degenerate_max_reprojection_px`` at 1 px (the jumped pose reprojects
    the anchor's feature tracks worse than the guess) that frame takes the guess's pose instead
    (status features) and stays on the truth."""
    from slam.config import SlamConfig
    from slam.frontend.tracking import Tracker
    from slam.pipeline import prepare

    prepare(SlamConfig())
    dense = Tracker._dense

    def jumping(self, frame, base):
        fitness, pose = dense(self, frame, base)
        if frame.index == 10 and pose is not None:
            pose = pose.copy()
            pose[:3, 3] += pose[:3, 2] * 0.05  # along the optical axis: a direction the wall pins
        return fitness, pose

    monkeypatch.setattr(Tracker, "_dense", jumping)
    clip = WallClip(n=16)
    error, status = {}, {}
    for name, option in (("off", {}), ("reprojection", {"degenerate_max_reprojection_px": 1.0})):
        out = track_dataset(clip, TrackingConfig(scale=1.0, keyframe_scale=1.0, **option))
        assert out.lost_frames == 0, out.counts
        status[name] = out.statuses[10]
        error[name] = float(np.linalg.norm(out.frame_poses[10][:3, 3] - clip.poses[10][:3, 3]))
    assert status["off"] == "degenerate" and error["off"] > 0.04, (status, error)
    assert status["reprojection"] == "features" and error["reprojection"] < 0.01, (status, error)


def test_frames_the_tracker_cannot_place_are_relocalised(data_dir):
    # tum_fr3_cabinet_keyframes: 0.7 s apart, 17-20 cm and 6-10 degrees between frames, a
    # low-texture cabinet. Neither the flow nor SIFT finds a guess on most of them, and the dense
    # step, started from the damped velocity, stays near it (12-18 cm off on frames 3-6).
    ds = open_dataset(data_dir / "tum_fr3_cabinet_keyframes", DatasetConfig(last=6))
    on = track_dataset(ds, TrackingConfig())
    off = track_dataset(ds, TrackingConfig(relocalise=False))

    def step_error(out, k):  # from frame k - 1 to k, against the ground truth (m, deg)
        T = np.linalg.inv(out.frame_poses[k - 1]) @ out.frame_poses[k]
        D = np.linalg.inv(np.linalg.inv(ds.frame_poses[k - 1]) @ ds.frame_poses[k]) @ T
        return np.linalg.norm(D[:3, 3]), np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))

    relocalised = [k for k, s in enumerate(on.statuses) if s == "relocalised"]
    assert len(relocalised) >= 3, on.statuses  # measured: frames 2, 3, 5, 6
    assert on.relocalisation_tries >= len(relocalised) and off.relocalisation_tries == 0
    for k in relocalised:
        if on.statuses[k - 1] not in ("lost", "new_segment"):
            translation, rotation = step_error(on, k)
            assert translation < 0.02 and rotation < 1.5, (k, translation, rotation)  # 0.5-1.2 cm, 0.4-0.8 deg
    # Without it the same frames are lost, or placed far off.
    for k in relocalised:
        assert off.statuses[k] in ("lost", "new_segment") or step_error(off, k)[0] > 0.05, (k, off.statuses)
    assert _ate(on, ds).rmse < 0.5 * _ate(off, ds).rmse, (_ate(on, ds).rmse, _ate(off, ds).rmse)


def test_relocalisation_holds_only_the_frames_it_registers(data_dir):
    from slam.config import VerifyConfig
    from slam.frontend.relocalise import Relocaliser

    ds = open_dataset(data_dir / "tum_fr3_cabinet_keyframes", DatasetConfig(last=5))
    relocaliser = Relocaliser(ds.intrinsics, 1.0, VerifyConfig(), max_gap=2)
    frames = [ds[k] for k in range(len(ds))]
    assert relocaliser.register(frames[1]) is None  # nothing remembered yet
    relocaliser.remember(frames[0], ds.frame_poses[0])
    assert relocaliser.register(frames[3]) is None and relocaliser.attempts == 0  # 3 frames back: not tried
    placed = 0
    for previous, frame in zip(frames[1:], frames[2:]):
        relocaliser.remember(previous, ds.frame_poses[previous.index])
        found = relocaliser.register(frame)
        placed += found is not None
        if found is not None:  # the pose is the remembered frame's, moved by the verified edge
            assert np.allclose(found[0], ds.frame_poses[previous.index] @ found[1].T_ij)
        verifier = relocaliser._verifier
        # Only the two frames of the last try: memory stays flat along a long failing stretch.
        assert set(verifier.keyframes) <= {previous.index, frame.index}
        assert {key[1] for key in verifier._features} <= {previous.index, frame.index}
        assert set(verifier._images) <= {previous.index, frame.index}
        assert all(set(key[:2]) <= {previous.index, frame.index} for key in verifier._results)
    assert relocaliser.attempts == 4 and placed >= 2, (relocaliser.attempts, placed)  # measured: frames 2, 3, 5
