"""Tracking on real TUM frames and on broken input: it must track, detect failure, and never
chain a failed step silently."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from slam.config import DatasetConfig, TrackingConfig
from slam.eval.metrics import absolute_trajectory_error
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


@pytest.fixture(scope="module")
def rpy60_tracked(rpy60):
    return track_dataset(rpy60, TrackingConfig())


def test_tracks_fast_rotations_of_fr1_rpy(rpy60, rpy60_tracked):
    out = rpy60_tracked
    assert out.lost_frames == 0 and out.segments == 1
    # The first 4 s of fr1_rpy turn up to 10 degrees per frame; dense odometry without a
    # feature guess drifts by decimetres here.
    assert _ate(out, rpy60).rmse < 0.08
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
    assert all(s in ("first", "dense", "features") for k, s in enumerate(out.statuses) if k not in broken)
    assert _ate(out, rpy60).rmse < 0.05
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
    assert out.statuses[start + 1 : start + 4] == ["dense"] * 3, out.statuses[start:]


def test_repeated_frame_is_tracked_as_no_motion(rpy60):
    order = list(range(30)) + [29] + list(range(30, 40))
    ds = EditedDataset(rpy60, order=order)
    ds.timestamps = np.concatenate([rpy60.timestamps[:30], [rpy60.timestamps[29] + 0.03], rpy60.timestamps[30:40] + 0.03])
    out = track_dataset(ds, TrackingConfig())
    step = np.linalg.inv(out.frame_poses[29]) @ out.frame_poses[30]
    assert np.linalg.norm(step[:3, 3]) < 0.01
    assert out.lost_frames == 0
