"""Loop detection time and peak memory against the number of keyframes.

Synthetic input, no dataset needed: a traversal of visits (5..30 keyframes each) to random
places (K / 100 places, so places recur), global descriptor = place centre + per-visit view
offset + noise, L2-normalised (``--dim``, 256 by default, like a PCA-reduced VLAD or a GeM
vector); ``--local`` RootSIFT-sized local features per keyframe drawn from the place's bank,
and a 16-word VLAD encoder for the SeqVLADs. Each (mode, size) runs in its own process, so the
peak RSS is that run's alone; "rss before" is the process after building the input, before
detection, "peak" its high-water mark.

    python benchmarks/loop_scaling.py                      # 1k, 5k, 20k; hierarchical + retrieval
    python benchmarks/loop_scaling.py --sizes 1000 2000 --modes hierarchical --max-pairs-per-link 20
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np

from _common import format_table, machine_line


class _Vlad:
    """VLAD over fixed centres: nearest centre, residual sums, signed square root, L2."""

    def __init__(self, centres: np.ndarray):
        self.centres = centres.astype(np.float32)
        self._c2 = (self.centres ** 2).sum(axis=1)

    def encode(self, local: np.ndarray) -> np.ndarray:
        out = np.zeros_like(self.centres)
        if len(local):
            nearest = (self._c2[None, :] - 2.0 * local @ self.centres.T).argmin(axis=1)
            np.add.at(out, nearest, local - self.centres[nearest])
        out = (np.sign(out) * np.sqrt(np.abs(out))).reshape(-1)
        norm = np.linalg.norm(out)
        return out / norm if norm > 0 else out


class _Descriptors:
    """The fields of KeyframeDescriptors that the detectors read."""

    def __init__(self, **fields):
        self.__dict__.update(fields)


def synthetic(n: int, dim: int, n_local: int, seed: int = 0):
    """(keyframes, descriptors, place per keyframe) of the traversal in the module docstring."""
    from sklearn.cluster import KMeans

    from slam.synth.descriptors import clustered_traversal
    from slam.types import Intrinsics, Keyframe

    t = clustered_traversal(n, dim, n_local, seed)
    place_arr, g, local, bank = t.place, t.global_descriptors, t.local, t.bank
    vlad = _Vlad(KMeans(16, n_init=1, random_state=seed).fit(bank.reshape(-1, 128)[:20000]).cluster_centers_)
    intr = Intrinsics(4, 4, 1.0, 1.0, 2.0, 2.0)
    rgb, depth = np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.float32)
    keyframes = [Keyframe(id=k, frame_index=k, timestamp=float(k), pose=np.eye(4), rgb=rgb, depth=depth,
                          intrinsics=intr) for k in range(n)]
    descriptors = _Descriptors(method="vlad", global_descriptors=g, local_descriptors=local,
                               keypoints=[np.zeros((n_local, 2))] * n, vlad=vlad,
                               words=t.words, bow=None)
    return keyframes, descriptors, place_arr


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_one(mode: str, n: int, dim: int, n_local: int, max_pairs: int | None) -> dict:
    """One detection in this process; returns its figures."""
    import sklearn.cluster  # noqa: F401  (import time is not detection time)
    import sklearn.decomposition  # noqa: F401

    from slam.config import HierarchicalConfig, LoopsConfig
    from slam.frontend.loops import detect_loops

    keyframes, descriptors, place = synthetic(n, dim, n_local)
    before = _rss_mb()
    config = LoopsConfig(hierarchical=HierarchicalConfig(max_pairs_per_link=max_pairs))
    start = time.perf_counter()
    result = detect_loops(mode, keyframes, descriptors, config)
    wall = time.perf_counter() - start
    same_place = float(np.mean([place[c.i] == place[c.j] for c in result.candidates])) if result.candidates else float("nan")
    topo = result.topology or {}
    return {"mode": mode, "keyframes": n, "seconds": wall, "candidates": len(result.candidates),
            "same_place": same_place, "k": topo.get("k"), "sequences": len(topo.get("sequences", [])) or None,
            "links": len(topo.get("graph_edges", [])) or None, "rss_before_mb": before, "peak_rss_mb": _rss_mb()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 5000, 20000])
    parser.add_argument("--modes", nargs="+", default=["hierarchical", "retrieval"])
    parser.add_argument("--dim", type=int, default=256, help="global descriptor dimension")
    parser.add_argument("--local", type=int, default=8, help="local features per keyframe")
    parser.add_argument("--max-pairs-per-link", type=int, default=None,
                        help="HierarchicalConfig.max_pairs_per_link (default: none, all pairs)")
    parser.add_argument("--child", nargs=2, metavar=("MODE", "N"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_one(args.child[0], int(args.child[1]), args.dim, args.local, args.max_pairs_per_link)))
        return
    print(machine_line())
    print(f"# synthetic: global dim {args.dim}, {args.local} local features per keyframe, "
          f"max_pairs_per_link={args.max_pairs_per_link}", flush=True)
    rows = []
    for n in args.sizes:
        for mode in args.modes:
            cmd = [sys.executable, __file__, "--child", mode, str(n), "--dim", str(args.dim), "--local", str(args.local)]
            if args.max_pairs_per_link is not None:
                cmd += ["--max-pairs-per-link", str(args.max_pairs_per_link)]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                last = (done.stderr.strip().splitlines() or ["?"])[-1]
                rows.append([mode, n, "FAILED", last] + [None] * 7)
                continue
            r = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append([r["mode"], r["keyframes"], r["seconds"], r["candidates"], r["same_place"], r["k"],
                         r["sequences"], r["links"], r["rss_before_mb"], r["peak_rss_mb"],
                         r["peak_rss_mb"] - r["rss_before_mb"]])
            print(f"# {mode} {n}: {r['seconds']:.2f} s", file=sys.stderr, flush=True)
    print(format_table(["mode", "keyframes", "seconds", "candidates", "same place", "K", "sequences",
                        "links", "rss before (MB)", "peak RSS (MB)", "detection peak (MB)"], rows))


if __name__ == "__main__":
    main()
