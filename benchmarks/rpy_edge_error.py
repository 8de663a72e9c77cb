"""Why ICP between two TUM fr1 RGB-D frames disagrees with the ground truth (issue 9, item 5).

For pairs of frames of ``tum_fr1_rpy`` that see the same scene, ICP is started *from the
ground-truth relative pose* and the script records how far it moves away (degrees, cm): the level
at which the depth data and the ground truth disagree. ICP converges to the same pose from any
start near the ground truth, so one ICP run per pair can be compared with the ground truth taken
at several times. Pair groups:

- ``long``: more than 2 s apart, ground-truth relative rotation under 30 degrees;
- ``short``: 5..15 frames (0.3..1 s at the subset's 15 Hz) apart, under 30 degrees;
- ``consec``: frames k and k+1 (67 ms apart);
- ``slow``: every pair of frames that both turn slower than 10 deg/s (under 30 degrees apart).

The angular speed of a frame is the ground-truth rotation between t-33 ms and t+33 ms over
66 ms. Ground truth is interpolated (slerp + linear) at any time; frames within 50 ms of a gap in
the 100 Hz motion capture (there is a 130 ms one) are left out.

Variants (full-resolution depth, 1 cm voxel, normals; point-to-plane ICP unless ``coloured``):

- ``repo``: the depth as the pipeline reads it (TUM fr1 colour calibration 517.3/516.5/318.6/255.3,
  undistorted with the colour camera's coefficients), depth scale 1.0;
- ``repo x1.035``: depth scaled by 1.035 (TUM's note on fr1);
- ``ros525``: depth back-projected as TUM recommends for its pre-registered depth (525, 319.5,
  239.5, no undistortion);
- ``repo rs30``: each depth row moved, with the ground-truth motion, from its read-out time to
  the frame's: rows read top to bottom over 30 ms centred on depth stamp + ``--depth-offset``;
- ``repo coloured``: coloured ICP as ``slam.frontend.verify`` runs it (2 cm, 30 iterations);
- ``repo colcomp``: the same, but each depth point takes its colour where it was in the colour
  image (ground-truth motion from depth stamp + ``--depth-offset`` to colour stamp +
  ``--colour-offset``) instead of at the same pixel.

Ground-truth times compared: the nearest 100 Hz sample to the colour stamp (``ds.frame_poses``,
what the pipeline and its evaluation use), the interpolated pose at the colour stamp, at the depth
stamp, and at the depth stamp plus a constant offset (``--offsets``: the best one per variant,
chosen on the long+short pairs, is reported, and the whole scan). A colour-only check follows:
the rotation between consecutive colour images (SIFT, rotation-only RANSAC fit of the bearing
vectors; the camera moves a few mm in 67 ms) against the ground truth at colour stamp + offset.

    python benchmarks/rpy_edge_error.py                      # ~5 min on 2 cores at load 3.5
    python benchmarks/rpy_edge_error.py --long 8 --short 4 --consec 8 --variant repo
    python benchmarks/rpy_edge_error.py --variant repo --variant "repo rs45" --depth-offset -25

Prints Markdown tables (deviations are medians over the pairs, count in brackets); asserts nothing.
"""

from __future__ import annotations

import argparse
import copy
import logging
import time
from pathlib import Path

import numpy as np

from _common import data_dir, format_table, machine_line

ROS525 = (525.0, 525.0, 319.5, 239.5)
SPEED_BINS = [(0, 30), (30, 60), (60, 90), (90, 1e9)]
DEFAULT_VARIANTS = ["repo", "repo x1.035", "ros525", "repo rs30", "repo coloured", "repo colcomp"]


# -- ground truth -------------------------------------------------------------------------------
class GroundTruth:
    """Ground truth interpolated at any time: slerp for rotation, linear for translation."""

    def __init__(self, trajectory, max_gap: float = 0.03, margin: float = 0.05) -> None:
        from scipy.spatial.transform import Rotation, Slerp

        order = np.argsort(trajectory.timestamps, kind="stable")
        self.t = trajectory.timestamps[order]
        self.poses = trajectory.poses[order]
        self._slerp = Slerp(self.t, Rotation.from_matrix(self.poses[:, :3, :3]))
        gaps = np.flatnonzero(np.diff(self.t) > max_gap)
        self._bad = [(self.t[k] - margin, self.t[k + 1] + margin) for k in gaps]
        self._range = (self.t[0] + margin, self.t[-1] - margin)

    def covers(self, t: float) -> bool:
        return self._range[0] <= t <= self._range[1] and not any(a < t < b for a, b in self._bad)

    def pose(self, t) -> np.ndarray:
        """(4, 4) T_world_cam at time t, or (N, 4, 4) for an array of times."""
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = np.tile(np.eye(4), (len(ts), 1, 1))
        out[:, :3, :3] = self._slerp(np.clip(ts, self.t[0], self.t[-1])).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(ts, self.t, self.poses[:, k, 3])
        return out[0] if np.ndim(t) == 0 else out

    def speed(self, t: float, half: float = 0.033) -> float:
        """Angular speed (deg/s) from the rotation between t-half and t+half."""
        a, b = self.pose(t - half), self.pose(t + half)
        return angle_deg(a[:3, :3].T @ b[:3, :3]) / (2 * half)


def angle_deg(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1.0, 1.0))))


def deviation(T_ref: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """(degrees, cm) between two relative poses."""
    D = np.linalg.inv(T_ref) @ T
    return angle_deg(D[:3, :3]), float(np.linalg.norm(D[:3, 3]) * 100)


def rel(poses: np.ndarray, i: int, j: int) -> np.ndarray:
    """T_ij = inv(T_world_i) @ T_world_j (maps frame j's points into frame i)."""
    return np.linalg.inv(poses[i]) @ poses[j]


# -- frames and clouds --------------------------------------------------------------------------
def depth_stamps(ds) -> np.ndarray:
    """Each frame's depth timestamp (TUM names the depth file by it), else its colour stamp."""
    out = []
    for record, t in zip(ds.records, ds.timestamps):
        try:
            out.append(float(record.depth_path.stem))
        except ValueError:
            out.append(float(t))
    return np.array(out)


def _points(depth: np.ndarray, K, scale: float, depth_max: float):
    fx, fy, cx, cy = K
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64) * scale
    mask = (z > 0) & (z < depth_max * scale)
    pts = np.stack([(u[mask] - cx) * z[mask] / fx, (v[mask] - cy) * z[mask] / fy, z[mask]], axis=1)
    return pts, mask, u[mask], v[mask]


def _finish(cloud, voxel: float):
    import open3d as o3d

    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=voxel * 4, max_nn=30))
    return cloud


def depth_cloud(depth: np.ndarray, K, *, scale: float = 1.0, voxel: float = 0.01, depth_max: float = 4.0,
                row_poses: np.ndarray | None = None):
    """Cloud of a depth image back-projected with K = (fx, fy, cx, cy).

    ``row_poses`` (H, 4, 4): per image row, the camera at that row's read-out time relative to the
    camera at the frame's reference time (rolling-shutter correction); None = global shutter.
    """
    import open3d as o3d

    pts, _, _, rows = _points(depth, K, scale, depth_max)
    if row_poses is not None:
        pts = np.einsum("nij,nj->ni", row_poses[rows, :3, :3], pts) + row_poses[rows, :3, 3]
    return _finish(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)), voxel)


def coloured_cloud(rgb: np.ndarray, depth: np.ndarray, K, *, voxel: float = 0.01, depth_max: float = 4.0,
                   depth_to_colour: np.ndarray | None = None):
    """Coloured cloud as ``Verifier._cloud`` builds it: colour of the same pixel. With
    ``depth_to_colour`` (4x4: colour camera at colour time <- depth camera at depth time), each
    point takes its colour where it projects in the colour image instead (bilinear)."""
    import cv2
    import open3d as o3d

    pts, mask, u, v = _points(depth, K, 1.0, depth_max)
    if depth_to_colour is None:
        colours = rgb[mask]
        keep = np.ones(len(pts), bool)
    else:
        fx, fy, cx, cy = K
        h, w = depth.shape
        q = pts @ depth_to_colour[:3, :3].T + depth_to_colour[:3, 3]
        uc, vc = fx * q[:, 0] / q[:, 2] + cx, fy * q[:, 1] / q[:, 2] + cy
        keep = (uc >= 0) & (uc <= w - 1) & (vc >= 0) & (vc <= h - 1)
        map_x = np.zeros((h, w), np.float32)
        map_y = np.zeros((h, w), np.float32)
        map_x[mask], map_y[mask] = uc, vc
        colours = cv2.remap(rgb, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[mask]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[keep]))
    cloud.colors = o3d.utility.Vector3dVector(colours[keep].astype(np.float64) / 255.0)
    return _finish(cloud, voxel)


def icp(source, target, init: np.ndarray, kind: str, max_distance: float, iterations: int):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if kind == "coloured":
        return reg.registration_colored_icp(
            source, target, max_distance, init, reg.TransformationEstimationForColoredICP(),
            reg.ICPConvergenceCriteria(max_iteration=iterations))
    return reg.registration_icp(
        source, target, max_distance, init, reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations))


# -- pairs --------------------------------------------------------------------------------------
def choose_pairs(poses: np.ndarray, ok: np.ndarray, speed: np.ndarray, t: np.ndarray,
                 n_long: int, n_short: int, n_consec: int, seed: int) -> list[tuple[str, int, int]]:
    rng = np.random.default_rng(seed)
    n = len(t)
    idx = np.flatnonzero(ok)

    def rot(i, j):
        return angle_deg(poses[i][:3, :3].T @ poses[j][:3, :3])

    long_all = [(i, j) for a, i in enumerate(idx) for j in idx[a + 1:] if t[j] - t[i] > 2.0 and rot(i, j) < 30]
    short_all = [(i, j) for i in idx for j in range(i + 5, min(i + 16, n)) if ok[j] and rot(i, j) < 30]
    consec_all = [(i, i + 1) for i in idx if i + 1 < n and ok[i + 1]]
    slow = np.flatnonzero(ok & (speed < 10))
    slow_all = [(int(i), int(j)) for a, i in enumerate(slow) for j in slow[a + 1:] if rot(i, j) < 30]

    def pick(pairs, k):
        if k >= len(pairs):
            return list(pairs)
        return [pairs[m] for m in sorted(rng.choice(len(pairs), size=k, replace=False))]

    out = [("long", int(i), int(j)) for i, j in pick(long_all, n_long)]
    out += [("short", int(i), int(j)) for i, j in pick(short_all, n_short)]
    out += [("consec", int(i), int(j)) for i, j in pick(consec_all, n_consec)]
    out += [("slow", i, j) for i, j in slow_all]
    return out


def parse_variant(text: str) -> dict:
    """``"repo x1.035"``, ``"ros525 rs30"``, ``"repo coloured"``, ``"repo colcomp"`` -> options."""
    parts = text.split()
    if not parts or parts[0] not in ("repo", "fr1raw", "ros525"):
        raise SystemExit(f"bad variant {text!r}: start with repo, fr1raw or ros525")
    out = dict(name=text, calibration=parts[0], scale=1.0, kind="p2plane", readout=None, colcomp=False)
    for p in parts[1:]:
        if p.startswith("x"):
            out["scale"] = float(p[1:])
        elif p.startswith("rs"):
            out["readout"] = float(p[2:]) / 1000
        elif p in ("coloured", "colcomp"):
            out["kind"] = "coloured"
            out["colcomp"] = p == "colcomp"
        else:
            raise SystemExit(f"bad variant option {p!r} in {text!r}")
    return out


def parse_offsets(text: str) -> list[float]:
    lo, hi, step = (float(x) for x in text.split(":"))
    return [round(float(x), 6) for x in np.arange(lo, hi + step / 2, step)]


# -- colour-only check --------------------------------------------------------------------------
def colour_rotations(ds, ks: list[int]) -> list[tuple[int, np.ndarray]]:
    """(k, R_k_k+1) from SIFT matches between colour frames k and k+1: rotation-only RANSAC on
    bearing vectors (2-point Kabsch, 0.003 rad inlier angle), refined on the inliers."""
    import cv2

    sift = cv2.SIFT_create(3000)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    K_inv = np.linalg.inv(ds.intrinsics.matrix)

    def kabsch(a, b):
        U, _, Vt = np.linalg.svd(b.T @ a)
        return U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt

    def bearings(p):
        b = (K_inv @ np.c_[p, np.ones(len(p))].T).T
        return b / np.linalg.norm(b, axis=1, keepdims=True)

    out = []
    for k in ks:
        feats = [sift.detectAndCompute(cv2.cvtColor(ds[x].rgb, cv2.COLOR_RGB2GRAY), None) for x in (k, k + 1)]
        if feats[0][1] is None or feats[1][1] is None:
            continue
        good = [m for m, n in (pair for pair in matcher.knnMatch(feats[0][1], feats[1][1], k=2) if len(pair) == 2)
                if m.distance < 0.75 * n.distance]
        if len(good) < 50:
            continue
        b1 = bearings(np.float64([feats[0][0][m.queryIdx].pt for m in good]))
        b2 = bearings(np.float64([feats[1][0][m.trainIdx].pt for m in good]))
        rng = np.random.default_rng(k)
        best = None
        for _ in range(300):
            pick = rng.choice(len(b1), 2, replace=False)
            R = kabsch(b1[pick], b2[pick])
            inliers = np.einsum("ij,ij->i", b1 @ R.T, b2) > np.cos(0.003)
            if best is None or inliers.sum() > best.sum():
                best = inliers
        for _ in range(3):
            R = kabsch(b1[best], b2[best])
            best = np.einsum("ij,ij->i", b1 @ R.T, b2) > np.cos(0.003)
        out.append((k, R.T))  # bearings: x_{k+1} = R x_k, so T_k_k+1 rotates by R.T
    return out


# -- the experiment -----------------------------------------------------------------------------
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=None, help="default: $SLAM_APP_DATA/tum_fr1_rpy")
    parser.add_argument("--long", type=int, default=12, help="pairs > 2 s apart (default 12)")
    parser.add_argument("--short", type=int, default=8, help="pairs 5..15 frames apart (default 8)")
    parser.add_argument("--consec", type=int, default=12, help="pairs k, k+1 (default 12)")
    parser.add_argument("--colour-pairs", type=int, default=40,
                        help="consecutive pairs for the colour-only check (0: skip; default 40)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--voxel", type=float, default=0.01)
    parser.add_argument("--max-distance", type=float, default=0.025, help="point-to-plane ICP (m)")
    parser.add_argument("--iterations", type=int, default=60, help="point-to-plane ICP")
    parser.add_argument("--offsets", default="-60:20:5", help="time offset scan LO:HI:STEP (ms)")
    parser.add_argument("--depth-offset", type=float, default=-27.5,
                        help="true depth time minus depth stamp (ms) used by rs* and colcomp")
    parser.add_argument("--colour-offset", type=float, default=-5.0,
                        help="true colour time minus colour stamp (ms) used by colcomp")
    parser.add_argument("--variant", action="append", default=None,
                        help=f"repeatable; default: {', '.join(DEFAULT_VARIANTS)}")
    parser.add_argument("--save", type=Path, default=None, help="pickle the raw ICP results here")
    args = parser.parse_args()
    logging.getLogger("slam").setLevel(logging.ERROR)

    from slam.config import DatasetConfig
    from slam.io import open_dataset

    root = args.dataset or data_dir() / "tum_fr1_rpy"
    print(machine_line())
    start = time.perf_counter()
    ds_u = open_dataset(root)  # as the pipeline reads it: undistorted on load
    ds_r = open_dataset(root, DatasetConfig(undistort=False))
    k = ds_u.intrinsics
    fr1 = (k.fx, k.fy, k.cx, k.cy)
    gt = GroundTruth(ds_u.ground_truth)
    t_c, t_d = ds_u.timestamps, depth_stamps(ds_u)
    ok = np.array([gt.covers(a - 0.06) and gt.covers(a + 0.06) and gt.covers(b - 0.06) and gt.covers(b + 0.06)
                   for a, b in zip(t_c, t_d)]) & ds_u.has_ground_truth
    speed = np.array([gt.speed(x) if o else np.nan for x, o in zip(t_d, ok)])
    poses_d = gt.pose(t_d)
    pairs = choose_pairs(poses_d, ok, speed, t_d, args.long, args.short, args.consec, args.seed)
    frames = sorted({f for _, i, j in pairs for f in (i, j)})
    dt = (t_d - t_c) * 1000
    print(f"# {root}: {len(ds_u)} frames, {ok.sum()} with usable ground truth; depth minus colour stamp "
          f"{dt.min():.1f}..{dt.max():.1f} ms (median |dt| {np.median(np.abs(dt)):.1f} ms); angular speed "
          f"median {np.nanmedian(speed):.0f} deg/s, {int(np.sum(speed < 10))} frames < 10 deg/s")
    counts = ", ".join(f"{g} {sum(p[0] == g for p in pairs)}" for g in ("long", "short", "consec", "slow"))
    print(f"# {len(pairs)} pairs ({counts}) over {len(frames)} frames; point-to-plane ICP voxel {args.voxel} m, "
          f"max distance {args.max_distance} m, {args.iterations} iterations; rs/colcomp use depth "
          f"{args.depth_offset:+g} ms, colour {args.colour_offset:+g} ms")

    variants = [parse_variant(v) for v in (args.variant or DEFAULT_VARIANTS)]
    offsets = parse_offsets(args.offsets)
    d_off, c_off = args.depth_offset / 1000, args.colour_offset / 1000
    poses_d_true, poses_c_true = gt.pose(t_d + d_off), gt.pose(t_c + c_off)
    hyp = {"colour, nearest sample": ds_u.frame_poses, "colour, interpolated": gt.pose(t_c),
           "depth, interpolated": poses_d}
    for off in offsets:
        hyp[f"depth{off:+g}"] = gt.pose(t_d + off / 1000)

    cache: dict = {}

    def frame(ds, f):
        if (id(ds), f) not in cache:
            fr = ds[f]
            cache[(id(ds), f)] = (fr.rgb, fr.depth)
        return cache[(id(ds), f)]

    results: dict[str, list[dict]] = {}
    cloud_cache: dict = {}
    for v in variants:
        t0 = time.perf_counter()
        ds, K = {"repo": (ds_u, fr1), "fr1raw": (ds_r, fr1), "ros525": (ds_r, ROS525)}[v["calibration"]]
        # A depth scale scales the whole cloud about the camera centre (x, y and z alike), so a
        # scaled variant reuses the unscaled clouds, scaled (normals do not change).
        key = (v["calibration"], v["kind"], v["colcomp"], v["readout"])
        if key not in cloud_cache:
            built = {}
            for f in frames:
                rgb, depth = frame(ds, f)
                if v["kind"] == "coloured":
                    d2c = np.linalg.inv(poses_c_true[f]) @ poses_d_true[f] if v["colcomp"] else None
                    built[f] = coloured_cloud(rgb, depth, K, voxel=args.voxel, depth_to_colour=d2c)
                    continue
                row_poses = None
                if v["readout"] is not None:
                    h = depth.shape[0]
                    row_t = t_d[f] + d_off + (np.arange(h) - (h - 1) / 2) / h * v["readout"]
                    row_poses = np.linalg.inv(poses_d_true[f]) @ gt.pose(row_t)
                built[f] = depth_cloud(depth, K, voxel=args.voxel, row_poses=row_poses)
            cloud_cache[key] = built
        clouds = cloud_cache[key]
        if v["scale"] != 1.0:
            clouds = {f: copy.deepcopy(c).scale(v["scale"], np.zeros(3)) for f, c in clouds.items()}
        rows = []
        coloured = v["kind"] == "coloured"
        for group, i, j in pairs:
            try:
                res = icp(clouds[j], clouds[i], rel(poses_d, i, j), v["kind"],
                          0.02 if coloured else args.max_distance, 30 if coloured else args.iterations)
                T, fit = np.asarray(res.transformation), float(res.fitness)
            except RuntimeError:
                T, fit = np.full((4, 4), np.nan), float("nan")
            rows.append(dict(group=group, i=i, j=j, T=T, fitness=fit))
        results[v["name"]] = rows
        print(f"# {v['name']}: {len(pairs)} ICP runs over {len(frames)} frames in {time.perf_counter() - t0:.0f} s",
              flush=True)

    if args.save is not None:
        import pickle

        with open(args.save, "wb") as fh:
            pickle.dump(dict(results=results, pairs=pairs, speed=speed, t_c=t_c, t_d=t_d,
                             frame_poses=ds_u.frame_poses, gt_t=gt.t, gt_poses=gt.poses), fh)

    def med(name, h, groups, select=None):
        devs = [deviation(rel(hyp[h], r["i"], r["j"]), r["T"]) for r in results[name]
                if r["group"] in groups and not np.isnan(r["T"][0, 0]) and (select is None or select(r))]
        if not devs:
            return float("nan"), float("nan"), 0
        return float(np.median([a for a, _ in devs])), float(np.median([b for _, b in devs])), len(devs)

    def cell(name, h, groups, select=None):
        a, b, m = med(name, h, groups, select)
        return f"{a:.2f} / {b:.1f} ({m})"

    names = [v["name"] for v in variants]
    best = {n: min(offsets, key=lambda o: med(n, f"depth{o:+g}", {"long", "short"})[0]) for n in names}

    # Table 1: the key table.
    header = ["ICP variant", "GT taken at", "long+short deg / cm", "consec deg / cm", "slow deg / cm"]
    table = []
    for n in names:
        hyps = ["colour, nearest sample", "colour, interpolated", "depth, interpolated"] if n == names[0] \
            else ["colour, nearest sample"] if " col" in n else []
        for h in hyps + [f"depth{best[n]:+g}"]:
            label = h if not h.startswith("depth") or h == "depth, interpolated" else f"depth stamp {best[n]:+g} ms (best)"
            table.append([n, label] + [cell(n, h, g) for g in ({"long", "short"}, {"consec"}, {"slow"})])
    print("\n## ICP started from the ground truth: how far it moves, median deg / cm (pairs)\n")
    print(format_table(header, table))

    # Table 2: offset scan.
    header = ["depth stamp + (ms)"] + [f"{n}: long+short / consec deg" for n in names]
    table = [[f"{o:+g}"] + [f"{med(n, f'depth{o:+g}', {'long', 'short'})[0]:.2f} / "
                            f"{med(n, f'depth{o:+g}', {'consec'})[0]:.2f}" for n in names] for o in offsets]
    print("\n## Ground truth at depth stamp + constant offset, median rotation deviation\n")
    print(format_table(header, table))

    # Table 3: deviation against angular speed (the faster of the two frames), non-consecutive pairs.
    shown = [(names[0], "depth, interpolated", "GT at depth stamp")]
    shown += [(n, f"depth{best[n]:+g}", f"GT at depth {best[n]:+g} ms") for n in names
              if n in (names[0], "repo rs30")]
    header = (["faster frame (deg/s)"] + [f"{n}, {label}: deg / cm (n)" for n, _, label in shown]
              + [f"consec {n}, {label}" for n, _, label in shown])
    table = []
    for lo, hi in SPEED_BINS:
        def sel(r, lo=lo, hi=hi):
            return lo <= max(speed[r["i"]], speed[r["j"]]) < hi
        table.append([f"{lo}-{hi:g}" if hi < 1e8 else f">{lo}"]
                     + [cell(n, h, {"long", "short", "slow"}, sel) for n, h, _ in shown]
                     + [cell(n, h, {"consec"}, sel) for n, h, _ in shown])
    print("\n## Deviation against angular speed: long, short and slow pairs; then frames k, k+1\n")
    print(format_table(header, table))

    # Table 4: colour-only consecutive rotations.
    if args.colour_pairs > 0:
        cand = [kk for kk in range(len(ds_u) - 1) if ok[kk] and ok[kk + 1]]
        ks = [cand[m] for m in np.linspace(0, len(cand) - 1, min(args.colour_pairs, len(cand))).astype(int)]
        rots = colour_rotations(ds_u, ks)
        scan = np.arange(-60, 30.1, 2.5)
        errs = {}
        for label, base in (("colour stamp", t_c), ("depth stamp", t_d)):
            e = []
            for o in scan:
                P = gt.pose(base + o / 1000)
                e.append([angle_deg((P[kk][:3, :3].T @ P[kk + 1][:3, :3]).T @ R) for kk, R in rots])
            errs[label] = np.array(e)  # (offsets, pairs)
        rng = np.random.default_rng(args.seed)
        table = []
        for label, e in errs.items():
            m = np.median(e, axis=1)
            boot = [scan[np.argmin(np.median(e[:, rng.integers(0, e.shape[1], e.shape[1])], axis=1))]
                    for _ in range(300)]
            lo, hi = np.percentile(boot, [5, 95])
            table.append([label, f"{m[list(scan).index(0)]:.2f}", f"{scan[np.argmin(m)]:+g} ({lo:+g}..{hi:+g})",
                          f"{m.min():.2f}"] + [f"{m[list(scan).index(o)]:.2f}" for o in (-30, -15, 15)])
        print(f"\n## Colour only: rotation of {len(rots)} consecutive colour pairs vs ground truth, median deg\n")
        print(format_table(["GT at", "offset 0", "best offset ms (90% bootstrap)", "at best",
                            "at -30", "at -15", "at +15"], table))
    print(f"\n# total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
