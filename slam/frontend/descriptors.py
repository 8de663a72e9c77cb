"""Keyframe descriptors for loop detection: local RootSIFT, VLAD, bag of words, CNN-GeM.

:func:`describe_keyframes` gives every keyframe

- local features: up to ``max_features`` RootSIFT keypoints and descriptors (always, whatever
  the method: verification and the sequence descriptors use them);
- visual words of those features in a flat BoW vocabulary (k-means, ``bow_vocabulary_size``
  words) with DBoW2-style tf-idf weights (:class:`BowVocabulary`);
- a VLAD encoder over a ``vocabulary_size``-word vocabulary (:class:`VladEncoder`), also used for
  SeqVLAD: one VLAD over the local features of all frames of a sequence;
- one global descriptor per keyframe, by ``method`` (:data:`GLOBAL_METHODS`):
  ``vlad`` (Jegou et al. 2010, with intra-normalisation, Arandjelovic & Zisserman 2013, and
  signed-square-root power normalisation), ``bow`` (the tf-idf vector, L2-normalised) or
  ``cnn-gem`` (GeM-pooled last conv layer of an ImageNet backbone, :mod:`slam.frontend.cnn`);
  optionally PCA-whitened (``pca_dim``).

Both vocabularies are fitted *without labels* on the run's own keyframes (k-means++ seeded,
sklearn; at most ``vocabulary_samples`` descriptors sampled) unless ``vocabulary_file`` names an
.npz written by :func:`save_vocabulary_file`. A keyframe without texture has no local features:
its VLAD / BoW rows are zero vectors (cosine 0 to everything), never NaN.

Results are cached per ``config_key`` (a hash of the config, the keyframe ids, timestamps and
images, the vocabulary/weights files and the library versions) as .npz files without pickles;
a cache made with another config or other keyframes is never reused: it is rebuilt, and the log
says what differed.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import cv2
import numpy as np
from threadpoolctl import ThreadpoolController
from tqdm import tqdm

from slam.config import DescriptorConfig
from slam.errors import SlamError
from slam.frontend.features import DESCRIPTOR_DIM, extract
from slam.io.atomic import atomic_path
from slam.types import Keyframe

log = logging.getLogger(__name__)

CACHE_FORMAT = 1
"""Bumped whenever what a cache file holds, or how it is computed, changes."""


# -- encoders -------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _threadpools() -> ThreadpoolController:
    return ThreadpoolController()


def _one_thread():
    """A context running BLAS / OpenMP on one thread. On this 2-core machine, shared with other
    jobs, the default two threads made the small matrix products of encoding 30x slower and
    the k-means fits 3-7x slower (spinning threads, measured at load 10); one thread is about
    as fast when the machine is idle.

    OpenMP's count is each thread's own; BLAS's is process-wide, and OpenBLAS takes a change of
    it only from the thread that made it (measured: restored from another thread, it stayed at
    1). So a context opened on a second thread must lie within one the first thread holds, as
    :func:`describe_keyframes` does around the BoW fit beside the VLAD one."""
    return _threadpools().limit(limits=1)


def _nearest_centre(descriptors: np.ndarray, centres: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """(N,) int32 index of the nearest centre (Euclidean) of each row; ties go to the lower index."""
    x = np.asarray(descriptors, np.float32).reshape(-1, DESCRIPTOR_DIM)
    out = np.empty(len(x), np.int32)
    c = np.asarray(centres, np.float32)
    c_sq = (c.astype(np.float64) ** 2).sum(axis=1).astype(np.float32)
    with _one_thread():
        for start in range(0, len(x), chunk):
            # |x - c|^2 = |x|^2 - 2 x.c + |c|^2; |x|^2 does not change the argmin
            d = c_sq[None, :] - 2.0 * (x[start:start + chunk] @ c.T)
            out[start:start + chunk] = np.argmin(d, axis=1)
    return out


@dataclass(eq=False)
class VladEncoder:
    """VLAD over a fixed vocabulary: centres (k, 128) float32.

    encode(local): residuals x - c_w summed per nearest word w, each word's sum L2-normalised
    (``intra_normalise``), signed square root (``power_normalise``), then one L2 normalisation
    of the whole (k * 128,) vector. Plain data: picklable, and :meth:`save` / :meth:`load` use
    .npz.
    """

    centres: np.ndarray
    intra_normalise: bool = True
    power_normalise: bool = True

    def __post_init__(self) -> None:
        self.centres = np.ascontiguousarray(self.centres, dtype=np.float32).reshape(-1, DESCRIPTOR_DIM)

    @property
    def size(self) -> int:
        """Number of visual words k."""
        return len(self.centres)

    @property
    def dim(self) -> int:
        """Length of a VLAD vector, k * 128."""
        return self.size * DESCRIPTOR_DIM

    def assign(self, local: np.ndarray) -> np.ndarray:
        """(N,) int32 nearest word of each local descriptor (N, 128)."""
        return _nearest_centre(local, self.centres)

    def aggregate(self, local: np.ndarray) -> np.ndarray:
        """(k, 128) float64 un-normalised residual sums of local descriptors (N, 128), N >= 0.

        Sums add up: ``finalise(aggregate(a) + aggregate(b)) == encode(concatenate([a, b]))``.
        """
        x = np.asarray(local, np.float32).reshape(-1, DESCRIPTOR_DIM)
        sums = np.zeros((self.size, DESCRIPTOR_DIM), np.float64)
        if len(x):
            words = self.assign(x)
            members = np.zeros((self.size, len(x)), np.float64)
            members[words, np.arange(len(x))] = 1.0
            with _one_thread():
                sums = members @ x.astype(np.float64) - members.sum(axis=1, keepdims=True) * self.centres
        return sums

    def finalise(self, sums: np.ndarray) -> np.ndarray:
        """The normalised VLAD vector (k * 128,) float32 of residual sums (k, 128)."""
        v = np.array(sums, dtype=np.float64).reshape(self.size, DESCRIPTOR_DIM)
        if self.intra_normalise:
            norms = np.linalg.norm(v, axis=1, keepdims=True)
            v = np.divide(v, norms, out=np.zeros_like(v), where=norms > 0)
        v = v.reshape(-1)
        if self.power_normalise:
            v = np.sign(v) * np.sqrt(np.abs(v))
        norm = np.linalg.norm(v)
        return (v / norm if norm > 0 else v).astype(np.float32)

    def encode(self, local: np.ndarray) -> np.ndarray:
        """VLAD (k * 128,) float32 of unit L2 norm of local RootSIFT (N, 128); N = 0 gives zeros."""
        return self.finalise(self.aggregate(local))

    def encode_set(self, locals_: Sequence[np.ndarray]) -> np.ndarray:
        """One VLAD over all local features of several frames (SeqVLAD), without concatenating
        them: equal to ``encode(np.concatenate(locals_))``."""
        sums = np.zeros((self.size, DESCRIPTOR_DIM), np.float64)
        for local in locals_:
            sums += self.aggregate(local)
        return self.finalise(sums)

    def save(self, path: Path) -> None:
        """Write the encoder to an .npz (atomically)."""
        with atomic_path(path) as tmp:
            np.savez(tmp, centres=self.centres, intra_normalise=self.intra_normalise,
                     power_normalise=self.power_normalise)

    @classmethod
    def load(cls, path: Path) -> VladEncoder:
        """Read an encoder written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            return cls(data["centres"], bool(data["intra_normalise"]), bool(data["power_normalise"]))


@dataclass(eq=False)
class BowVocabulary:
    """A flat bag-of-words vocabulary: centres (W, 128) float32 and idf (W,) float64 weights.

    As in DBoW2 (Galvez-Lopez & Tardos 2012): a keyframe's vector has, per word w, tf-idf
    weight (n_w / n) * idf_w, with idf_w = log(N / N_w) over the N training images, N_w of which
    contain w (clamped at 1 for words no training image has), and is L1-normalised. Two vectors
    score 1 - 0.5 * |v1 - v2|_1, in [0, 1] (1: same histogram, 0: no word in common).
    """

    centres: np.ndarray
    idf: np.ndarray

    def __post_init__(self) -> None:
        self.centres = np.ascontiguousarray(self.centres, dtype=np.float32).reshape(-1, DESCRIPTOR_DIM)
        self.idf = np.asarray(self.idf, dtype=np.float64).reshape(-1)
        if len(self.idf) != len(self.centres):
            raise ValueError(f"{len(self.centres)} words but {len(self.idf)} idf weights")

    @property
    def size(self) -> int:
        """Number of words W."""
        return len(self.centres)

    def quantise(self, local: np.ndarray) -> np.ndarray:
        """(N,) int32 word ids of local RootSIFT descriptors (N, 128)."""
        return _nearest_centre(local, self.centres)

    def vector(self, words: np.ndarray) -> np.ndarray:
        """Dense (W,) float64 L1-normalised tf-idf vector of word ids (N,); zeros if N = 0 (or
        every word has idf 0)."""
        words = np.asarray(words, dtype=np.int64).reshape(-1)
        counts = np.bincount(words, minlength=self.size).astype(np.float64)
        v = counts / max(len(words), 1) * self.idf
        total = v.sum()
        return v / total if total > 0 else v

    def vectors(self, words: Sequence[np.ndarray]) -> np.ndarray:
        """(K, W) float64 stacked :meth:`vector` of K word arrays."""
        return np.stack([self.vector(w) for w in words]) if len(words) else np.zeros((0, self.size))

    @staticmethod
    def score(v1: np.ndarray, v2: np.ndarray) -> float:
        """DBoW2's L1 score of two L1-normalised vectors, 1 - 0.5 * |v1 - v2|_1, in [0, 1].

        Computed as DBoW2 does, over the words both have: sum(|a| + |b| - |a - b|) / 2, which
        for non-negative vectors is sum(min(a, b)); so an empty (zero) vector scores 0, not 1.
        """
        a, b = np.asarray(v1, np.float64).reshape(-1), np.asarray(v2, np.float64).reshape(-1)
        return float(np.minimum(a, b).sum())

    @staticmethod
    def score_matrix(a: np.ndarray, b: Optional[np.ndarray] = None, chunk: int = 64) -> np.ndarray:
        """(M, N) L1 scores between the rows of a (M, W) and b (N, W) (b = a if None)."""
        a = np.asarray(a, np.float64)
        b = a if b is None else np.asarray(b, np.float64)
        out = np.empty((len(a), len(b)))
        for start in range(0, len(a), chunk):
            out[start:start + chunk] = np.minimum(a[start:start + chunk, None, :], b[None, :, :]).sum(axis=2)
        return out

    @classmethod
    def with_idf_from(cls, centres: np.ndarray, words: Sequence[np.ndarray]) -> BowVocabulary:
        """A vocabulary whose idf is computed from the words of N training images."""
        size = len(centres)
        images_with_word = np.zeros(size, np.int64)
        for w in words:
            images_with_word[np.unique(np.asarray(w, np.int64))] += 1
        idf = np.log(max(len(words), 1) / np.maximum(images_with_word, 1))
        return cls(centres, idf)


@dataclass(eq=False)
class PcaWhitening:
    """PCA whitening fitted on a run's global descriptors: x -> L2-normalise(((x - mean) @
    components.T) / sqrt(variance + eps)). All-zero rows (keyframes without features) stay zero."""

    mean: np.ndarray  # (D,)
    components: np.ndarray  # (d, D)
    scale: np.ndarray  # (d,) 1 / sqrt(variance + eps)

    @property
    def dim(self) -> int:
        return len(self.components)

    @classmethod
    def fit(cls, x: np.ndarray, dim: int) -> PcaWhitening:
        """Fit on the rows of x (K, D) that are not all zero; dim <= min(rows - 1, D)."""
        rows = np.asarray(x, np.float64)[np.abs(x).sum(axis=1) > 0]
        mean = rows.mean(axis=0)
        _, s, vt = np.linalg.svd(rows - mean, full_matrices=False)
        variance = s[:dim] ** 2 / max(len(rows) - 1, 1)
        eps = 1e-6 * max(float(variance.max(initial=0.0)), 1e-12)
        scale = 1.0 / np.sqrt(variance + eps)
        return cls(mean.astype(np.float32), vt[:dim].astype(np.float32), scale.astype(np.float32))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, D) or (D,) -> (N, d) or (d,) float32 whitened rows of unit L2 norm."""
        x = np.asarray(x, np.float32)
        flat = x.reshape(-1, x.shape[-1])
        y = ((flat - self.mean) @ self.components.T) * self.scale
        norms = np.linalg.norm(y, axis=1, keepdims=True)
        y = np.divide(y, norms, out=np.zeros_like(y), where=norms > 0)
        y[np.abs(flat).sum(axis=1) == 0] = 0.0
        return y.reshape(*x.shape[:-1], self.dim).astype(np.float32)


# -- the result -----------------------------------------------------------------------------------
@dataclass(eq=False)
class KeyframeDescriptors:
    """Descriptors of K keyframes; row / item k belongs to ``keyframes[k]``.

    method: "vlad" | "cnn-gem" | "bow": what ``global_descriptors`` are;
    global_descriptors: (K, D) float32, rows L2-normalised (cosine similarity = dot product),
    an all-zero row for a VLAD/BoW keyframe without local features; D = 128 * vocabulary_size
    (vlad), bow_vocabulary_size (bow), 1280 / 2048 (cnn-gem), or pca_dim when whitened;
    local_descriptors: K arrays (N_i, 128) float32 RootSIFT (N_i may be 0), whatever the method;
    keypoints: K arrays (N_i, 2) float32 pixel coordinates (u, v) at keyframe scale;
    vlad: the VLAD encoder (per-frame VLAD and SeqVLAD share its vocabulary; its output is not
    PCA-whitened: apply ``pca.apply`` for the whitened space of a vlad run);
    words: K arrays (N_i,) int32 BoW word ids of the local features;
    bow: the BoW vocabulary (idf, ``vector(words)``, ``score``);
    config_key: hash identifying config + keyframes (the cache key);
    keyframe_ids: (K,) int64 ids of the keyframes described;
    pca: the whitening applied to the global descriptors, None if ``pca_dim`` is None;
    bag: (bow, words) once fitted; bow_config: when ``bag`` is not given, the settings they are fitted with on first
    use (the same seeded fit as at description time, so the same words): only the bag-of-words
    detector and the ``bow`` method need them, and a 1000-word vocabulary costs seconds a run;
    bow_fit_seconds: the seconds of a BoW fit run beside the description (``with_bow``), still
    owed to the bag-of-words detector's time (None when there was none: fitted on first use, in
    the bow method's description, or read from the cache); bow_wait_seconds: of the
    description's time, the part spent waiting for that fit once the rest was done.
    """

    method: str
    global_descriptors: np.ndarray
    local_descriptors: list[np.ndarray]
    keypoints: list[np.ndarray]
    vlad: VladEncoder
    config_key: str
    keyframe_ids: Optional[np.ndarray] = None
    pca: Optional[PcaWhitening] = None
    bag: Optional[tuple[BowVocabulary, list[np.ndarray]]] = field(default=None, repr=False)
    bow_config: Optional[DescriptorConfig] = field(default=None, repr=False)
    bow_fit_seconds: Optional[float] = None
    bow_wait_seconds: float = 0.0

    def __post_init__(self) -> None:
        if self.bag is None and self.bow_config is None:
            raise ValueError("without a bag (BoW vocabulary, words), bow_config says how to fit it")

    def __len__(self) -> int:
        return len(self.global_descriptors)

    @property
    def bow(self) -> BowVocabulary:
        return self._bag()[0]

    @property
    def words(self) -> list[np.ndarray]:
        return self._bag()[1]

    @property
    def has_bow(self) -> bool:
        """Whether the BoW vocabulary and words exist yet (else the first use fits them)."""
        return self.bag is not None

    def release_local_features(self) -> None:
        """Drop the local features (RootSIFT and keypoints, ~0.5 MB a keyframe) once nothing will
        detect or verify with them: what a long run holds at its memory peak, the mesh
        extraction. The global descriptors, the encoders and the BoW words (if fitted) stay.
        Afterwards ``local_descriptors`` and ``keypoints`` are empty lists, and a BoW fit needing
        them raises :class:`SlamError`."""
        self.local_descriptors = []
        self.keypoints = []

    @property
    def released(self) -> bool:
        """Whether :meth:`release_local_features` ran (a described keyframe always has its entry,
        if an empty one)."""
        return len(self.local_descriptors) != len(self.global_descriptors)

    def _bag(self) -> tuple[BowVocabulary, list[np.ndarray]]:
        if self.bag is None:
            if self.released:
                raise SlamError("the local features of these descriptors were released; the BoW vocabulary "
                                "can no longer be fitted on them")
            self.bag = _bag_of_words(self.local_descriptors, self.bow_config)
        return self.bag


# -- global descriptors by name -------------------------------------------------------------------
@dataclass
class _Described:
    """What every global method may use."""

    keyframes: Sequence[Keyframe]
    local: list[np.ndarray]
    vlad: VladEncoder
    bag: Optional[tuple[BowVocabulary, list[np.ndarray]]]   # only for the bow method
    config: DescriptorConfig
    progress: bool


def _vlad_globals(d: _Described) -> np.ndarray:
    return np.stack([d.vlad.encode(x) for x in d.local]).astype(np.float32)


def _bow_globals(d: _Described) -> np.ndarray:
    bow, words = d.bag
    v = bow.vectors(words)
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norms, out=np.zeros_like(v), where=norms > 0).astype(np.float32)


def _cnn_gem_globals(d: _Described) -> np.ndarray:
    import torch

    from slam.frontend.cnn import GemDescriptor, load_backbone  # torch only when asked for

    cfg = d.config
    torch.manual_seed(cfg.seed)  # the run does not import torch, so it is seeded here, on first use
    describe = GemDescriptor(load_backbone(cfg.cnn_backbone, cfg.cnn_weights), cfg.cnn_image_size, cfg.gem_p)
    with tqdm(total=len(d.keyframes), desc="cnn-gem", unit="kf", disable=not d.progress) as bar:
        return describe([kf.rgb for kf in d.keyframes], progress=bar.update)


GLOBAL_METHODS: dict[str, Callable[[_Described], np.ndarray]] = {
    "vlad": _vlad_globals,
    "bow": _bow_globals,
    "cnn-gem": _cnn_gem_globals,
}
"""``DescriptorConfig.method`` -> function computing the (K, D) global descriptors."""


# -- the entry point ------------------------------------------------------------------------------
def describe_keyframes(
    keyframes: list[Keyframe],
    config: DescriptorConfig,
    cache_dir: Path | None = None,
    progress: bool = False,
    precomputed: Optional[KeyframeFeatures] = None,
    with_bow: bool = False,
) -> KeyframeDescriptors:
    """Describe keyframes for loop detection (see the module docstring).

    keyframes: their ``rgb`` (HxWx3 uint8 RGB) is what is described, ``id`` and ``timestamp``
    identify them; config: the descriptor settings; cache_dir: if given, results are read from
    / written to ``descriptors-<key>.npz`` (and local features to ``features-<key>.npz``)
    there; progress: show tqdm progress bars; precomputed: RootSIFT already extracted while
    tracking (:class:`KeyframeFeatures`), used where the cache has none; with_bow: fit the BoW
    vocabulary and words now (for a bag-of-words detector to come), on a second thread beside the
    VLAD fit, rather than on first use; its seconds are in ``bow_fit_seconds``, the wait for it
    in ``bow_wait_seconds``.

    Raises SlamError with what to do when there are no keyframes, too few local features to
    fit a vocabulary, a vocabulary file that does not fit the config, or (cnn-gem) no usable
    weights file.
    """
    if not keyframes:
        raise SlamError("no keyframes to describe (tracking produced none)")
    _check_inputs(config)
    fingerprint = keyframes_fingerprint(keyframes)
    key = config_key(config, fingerprint)
    cache = None if cache_dir is None else Path(cache_dir) / f"descriptors-{key[:20]}.npz"
    if cache is not None:
        cached = _load_descriptors(cache, key, config)
        if cached is not None:
            log.info("descriptors of %d keyframes read from cache %s", len(keyframes), cache)
            return cached
        _log_cache_miss(Path(cache_dir), "descriptors", config, fingerprint)

    start = time.perf_counter()
    keypoints, local = _local_features(keyframes, config, fingerprint, cache_dir, progress, precomputed)
    bag, bow_seconds, waited = None, None, 0.0
    # The BoW fit runs on a second thread beside the VLAD fit and encoding: each k-means fit is on
    # one BLAS thread and releases the GIL, so side by side they take about the longer one's time
    # on two cores, with the same centres as one after the other (session 25: the demo's 4.8 s
    # VLAD and 7.4 s BoW fits). This thread holds the one-thread limit until that fit is joined
    # (see _one_thread); cnn-gem's torch then runs outside it.
    with _one_thread(), ThreadPoolExecutor(max_workers=1, thread_name_prefix="bow-fit") as pool:
        bow_fit = pool.submit(_timed_bag_of_words, local, config) if with_bow or config.method == "bow" else None
        vlad = _vlad_vocabulary(local, config)
        if config.method == "vlad":
            global_descriptors = GLOBAL_METHODS["vlad"](_Described(keyframes, local, vlad, None, config, progress))
        if bow_fit is not None:
            bag, bow_seconds, waited = _bag_result(bow_fit, required=config.method == "bow")
    if config.method != "vlad":
        global_descriptors = GLOBAL_METHODS[config.method](_Described(keyframes, local, vlad, bag, config, progress))
    if config.method == "bow":  # its words are the description's own work, nothing owed to the detector
        bow_seconds = None
    pca = _whitening(global_descriptors, config.pca_dim)
    if pca is not None:
        global_descriptors = pca.apply(global_descriptors)
    result = KeyframeDescriptors(
        method=config.method,
        global_descriptors=np.ascontiguousarray(global_descriptors, dtype=np.float32),
        local_descriptors=local,
        keypoints=keypoints,
        vlad=vlad,
        config_key=key,
        keyframe_ids=np.array([kf.id for kf in keyframes], dtype=np.int64),
        pca=pca,
        bag=bag,
        bow_config=config,
        bow_fit_seconds=bow_seconds,
        bow_wait_seconds=waited,
    )
    if bow_seconds is not None:
        log.info("described %d keyframes (%s, D=%d) in %.1f s; the BoW vocabulary beside it in %.1f s",
                 len(keyframes), config.method, result.global_descriptors.shape[1],
                 time.perf_counter() - start - waited, bow_seconds)
    else:
        log.info("described %d keyframes (%s, D=%d) in %.1f s", len(keyframes), config.method,
                 result.global_descriptors.shape[1], time.perf_counter() - start)
    if cache is not None:
        _save_descriptors(cache, result, config, fingerprint)
    return result


def _check_inputs(config: DescriptorConfig) -> None:
    """Fail before any work on what cannot work (missing files)."""
    if config.vocabulary_file is not None and not Path(config.vocabulary_file).is_file():
        raise SlamError(f"descriptors.vocabulary_file {config.vocabulary_file} does not exist")
    if config.method == "cnn-gem":
        from slam.frontend.cnn import weights_howto

        if config.cnn_weights is None:
            raise SlamError(
                f"descriptors.method=cnn-gem needs ImageNet weights for {config.cnn_backbone}: "
                f"{weights_howto(config.cnn_backbone)}"
            )
        if not Path(config.cnn_weights).expanduser().is_file():
            raise SlamError(
                f"descriptors.cnn_weights {config.cnn_weights} does not exist; {weights_howto(config.cnn_backbone)}"
            )


class KeyframeFeatures:
    """RootSIFT of keyframes extracted on a worker thread as the tracker makes them, so that the
    description stage finds them done: tracking leaves part of the second core idle (127 % CPU on
    the demo's frames; less is left where the decoder has large PNGs) and OpenCV releases the GIL
    while it detects. The same features as extracted later
    (``extract`` is deterministic for an image). ``submit`` takes each new keyframe; ``get``
    waits for one's result (None for a keyframe never submitted); ``close`` drops the rest.
    With ``fallback`` (:func:`slam.frontend.verify.fallback_extractor`), loop verification's
    ASIFT is extracted too, on a third thread at nice 19, until ``fallback_results`` (the
    verifier calls it before its first candidate); OpenCV runs on one thread meanwhile."""

    def __init__(self, max_features: int, fallback: Optional[Callable[[np.ndarray], tuple]] = None):
        from concurrent.futures import ThreadPoolExecutor

        self.max_features = max_features
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rootsift", initializer=_lower_priority,
                                        initargs=(10,))
        self._futures: dict = {}
        # fallback: loop verification's second-stage features of an image (ASIFT), computed on
        # a third thread at the lowest priority from what the other two leave idle, until
        # fallback_results() is called; only its finished results are kept.
        self._fallback = fallback
        self._fallback_pool = None
        self._fallback_futures: dict = {}
        self._opencv_threads: Optional[int] = None
        if fallback is not None:
            self._fallback_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="asift",
                                                     initializer=_lower_priority, initargs=(19,))
            # OpenCV's own worker threads would run these detections at the tracker's priority
            # (demo frames: tracking 35.8 -> 41.4 s beside them; on one OpenCV thread 37.7 ->
            # 37.6 s while 155 keyframes were done); one thread makes the nice hold.
            self._opencv_threads = cv2.getNumThreads()
            cv2.setNumThreads(1)

    def submit(self, keyframe: Keyframe) -> None:
        self._futures[keyframe.id] = self._pool.submit(extract, keyframe.rgb, "rootsift",
                                                       max_features=self.max_features)
        if self._fallback_pool is not None:
            self._fallback_futures[keyframe.id] = self._fallback_pool.submit(_timed, self._fallback, keyframe.rgb)

    def get(self, keyframe: Keyframe) -> Optional[tuple[np.ndarray, np.ndarray]]:
        future = self._futures.pop(keyframe.id, None)
        return None if future is None else future.result()

    def fallback_results(self) -> dict[int, tuple[np.ndarray, np.ndarray, float]]:
        """Stop the fallback worker (the keyframes not started are dropped, the one under way
        is finished) and return {keyframe id: (keypoints, descriptors, CPU seconds)} of those done."""
        if self._fallback_pool is None:
            return {}
        for future in self._fallback_futures.values():
            future.cancel()
        self._fallback_pool.shutdown(wait=True)
        # side work that failed is left to the verifier, which computes (or fails) in the open
        done = {k: f.result() for k, f in self._fallback_futures.items()
                if not f.cancelled() and f.exception() is None}
        self._fallback_futures.clear()
        self._fallback_pool = None
        self._restore_opencv_threads()
        return done

    def close(self) -> None:
        for future in self._futures.values():
            future.cancel()
        self._futures.clear()
        self._pool.shutdown(wait=True)
        self.fallback_results()

    def _restore_opencv_threads(self) -> None:
        if self._opencv_threads is not None:
            cv2.setNumThreads(self._opencv_threads)
            self._opencv_threads = None


def _timed(function: Callable[[np.ndarray], tuple], image: np.ndarray) -> tuple:
    """function(image)'s two results and the CPU seconds of the calling thread it took."""
    start = time.thread_time()
    first, second = function(image)
    return first, second, time.thread_time() - start


def _lower_priority(nice: int) -> None:
    """Lower the calling thread's scheduling priority to ``nice`` (Linux: nice is per thread), so
    that work done on the side yields the cores to the tracker and the frame decoder (the RootSIFT
    worker at 10: on tum_fr1_rpy, without it, tracking was 1-2 s slower; the ASIFT one at 19)."""
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (AttributeError, OSError, PermissionError):
        pass


def _local_features(keyframes: Sequence[Keyframe], config: DescriptorConfig, fingerprint: str,
                    cache_dir: Optional[Path], progress: bool,
                    precomputed: Optional[KeyframeFeatures] = None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """RootSIFT of every keyframe (taken from ``precomputed`` where it has them, with the same
    ``max_features``), cached apart from the rest so that configs differing only in the global
    method or vocabularies share them."""
    if precomputed is not None and precomputed.max_features != config.max_features:
        precomputed = None
    key = _digest({"format": CACHE_FORMAT, "opencv": cv2.__version__, "kind": "rootsift",
                   "max_features": config.max_features, "keyframes": fingerprint})
    cache = None if cache_dir is None else Path(cache_dir) / f"features-{key[:20]}.npz"
    if cache is not None and cache.is_file():
        try:
            with np.load(cache, allow_pickle=False) as data:
                if str(data["key"]) == key:
                    return (_split(data["keypoints"], data["offsets"]), _split(data["descriptors"], data["offsets"]))
            log.info("local-feature cache %s holds another key; extracting anew", cache)
        except (OSError, KeyError, ValueError) as exc:
            log.warning("local-feature cache %s is unreadable (%s); extracting anew", cache, exc)
    keypoints, local = [], []
    for kf in tqdm(keyframes, desc="RootSIFT", unit="kf", disable=not progress):
        done = precomputed.get(kf) if precomputed is not None else None
        uv, desc = done if done is not None else extract(kf.rgb, "rootsift", max_features=config.max_features)
        keypoints.append(uv)
        local.append(desc)
    empty = [kf.id for kf, x in zip(keyframes, local) if len(x) == 0]
    if empty:
        log.info("%d keyframe(s) without local features (no texture): ids %s", len(empty), empty[:20])
    if cache is not None:
        offsets = np.cumsum([0] + [len(x) for x in local]).astype(np.int64)
        with atomic_path(cache) as tmp:
            np.savez(tmp, key=np.array(key), offsets=offsets,
                     keypoints=np.concatenate(keypoints).astype(np.float32),
                     descriptors=np.concatenate(local).astype(np.float32))
    return keypoints, local


# -- vocabularies ---------------------------------------------------------------------------------
def fit_centres(local: Sequence[np.ndarray], size: int, samples: int, seed: int, minibatch: bool,
                iterations: int = 100) -> np.ndarray:
    """k-means++ (seeded, sklearn) centres (size, 128) float32 of at most ``samples`` local
    descriptors drawn uniformly from all keyframes. ``minibatch``: MiniBatchKMeans (for large
    vocabularies) instead of Lloyd's KMeans. Raises SlamError with fewer descriptors than words.
    """
    from sklearn.cluster import KMeans, MiniBatchKMeans

    counts = np.array([len(x) for x in local], dtype=np.int64)
    total = int(counts.sum())
    if total < size:
        raise SlamError(
            f"only {total} local features in {len(local)} keyframes: too few to fit a "
            f"{size}-word vocabulary; lower descriptors.vocabulary_size / bow_vocabulary_size, "
            f"or give descriptors.vocabulary_file"
        )
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(total, size=min(samples, total), replace=False))
    offsets = np.concatenate([[0], np.cumsum(counts)])
    rows = []
    for k, x in enumerate(local):
        inside = chosen[(chosen >= offsets[k]) & (chosen < offsets[k + 1])] - offsets[k]
        if len(inside):
            rows.append(x[inside])
    # float64: sklearn's float32 distance path upcasts chunk by chunk and is several times slower
    data = np.concatenate(rows).astype(np.float64)
    if minibatch:
        model = MiniBatchKMeans(n_clusters=size, init="k-means++", n_init=1, batch_size=4096, random_state=seed)
    else:
        # Elkan's triangle-inequality bounds skip most distance computations and give Lloyd's
        # centres to the bit (one thread; checked on the demo's and tum_fr1_rpy's features) in
        # three quarters of its time at 64 words (session 25)
        model = KMeans(n_clusters=size, init="k-means++", n_init=1, max_iter=iterations, random_state=seed,
                       algorithm="elkan")
    with _one_thread():
        model.fit(data)
    return model.cluster_centers_.astype(np.float32)


def _vlad_vocabulary(local: list[np.ndarray], config: DescriptorConfig) -> VladEncoder:
    """The VLAD encoder: from ``vocabulary_file`` when it holds VLAD centres, else fitted."""
    vlad_centres = None
    if config.vocabulary_file is not None:
        vlad_centres, _, _ = _read_vocabulary_file(Path(config.vocabulary_file), config)
    if vlad_centres is None:
        start = time.perf_counter()
        vlad_centres = fit_centres(local, config.vocabulary_size, config.vocabulary_samples, config.seed,
                                   minibatch=False, iterations=config.vocabulary_iterations)
        log.info("fitted a %d-word VLAD vocabulary on the keyframes in %.1f s", config.vocabulary_size,
                 time.perf_counter() - start)
    return VladEncoder(vlad_centres, config.intra_normalise, config.power_normalise)


def _bag_result(fit, required: bool):
    """(bag, its fit's seconds, seconds waited for it) of a BoW fit run beside the description.
    A fit that is not ``required`` (only for a detector to come) and fails for too few features
    gives (None, None, waited): the detector meets that error on first use, as it would have."""
    start = time.perf_counter()
    try:
        bag, seconds = fit.result()
    except SlamError:
        if required:
            raise
        bag, seconds = None, None
    return bag, seconds, (0.0 if required else time.perf_counter() - start)


def _timed_bag_of_words(local: list[np.ndarray], config: DescriptorConfig):
    """(:func:`_bag_of_words`, the seconds it took)."""
    start = time.perf_counter()
    bag = _bag_of_words(local, config)
    return bag, time.perf_counter() - start


def _bag_of_words(local: list[np.ndarray], config: DescriptorConfig) -> tuple[BowVocabulary, list[np.ndarray]]:
    """The BoW vocabulary (from ``vocabulary_file`` or fitted) and the words of every keyframe."""
    bow_centres = bow_idf = None
    if config.vocabulary_file is not None:
        _, bow_centres, bow_idf = _read_vocabulary_file(Path(config.vocabulary_file), config)
    if bow_centres is None:
        start = time.perf_counter()
        size = config.bow_vocabulary_size
        total = sum(len(x) for x in local)
        if size > total // 2 >= config.vocabulary_size:
            # A short or low-texture run: fewer features than the BoW vocabulary has words. The
            # VLAD vocabulary fitted, so the run has texture; the BoW one shrinks to fit, and says so.
            log.warning("only %d local features: bow_vocabulary_size=%d reduced to %d for this run "
                        "(give descriptors.vocabulary_file for a fixed vocabulary)", total, size, total // 2)
            size = total // 2
        bow_centres = fit_centres(local, size, config.vocabulary_samples, config.seed + 1, minibatch=True)
        log.info("fitted a %d-word BoW vocabulary on the keyframes in %.1f s", size, time.perf_counter() - start)
    words = [_nearest_centre(x, bow_centres) for x in local]
    if bow_idf is None:
        bow = BowVocabulary.with_idf_from(bow_centres, words)
    else:
        bow = BowVocabulary(bow_centres, bow_idf)
    return bow, words


def save_vocabulary_file(path: Path, vlad: VladEncoder, bow: BowVocabulary) -> Path:
    """Write both vocabularies (VLAD centres, BoW centres and idf) to an .npz for
    ``descriptors.vocabulary_file``, e.g. to reuse one fitted on a long run. Returns the path."""
    path = Path(path)
    with atomic_path(path) as tmp:
        np.savez(tmp, format=np.array(CACHE_FORMAT), vlad_centres=vlad.centres, bow_centres=bow.centres,
                 bow_idf=bow.idf)
    return path


def _read_vocabulary_file(path: Path, config: DescriptorConfig):
    """(vlad_centres | None, bow_centres | None, bow_idf | None) from a vocabulary .npz."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise SlamError(f"cannot read descriptors.vocabulary_file {path}: {exc}") from None
    vlad_centres, bow_centres = arrays.get("vlad_centres"), arrays.get("bow_centres")
    if vlad_centres is None and bow_centres is None:
        raise SlamError(f"descriptors.vocabulary_file {path} holds neither vlad_centres nor bow_centres "
                        f"(write it with save_vocabulary_file)")
    for name, centres, size, option in (("VLAD", vlad_centres, config.vocabulary_size, "vocabulary_size"),
                                       ("BoW", bow_centres, config.bow_vocabulary_size, "bow_vocabulary_size")):
        if centres is None:
            continue
        if centres.ndim != 2 or centres.shape[1] != DESCRIPTOR_DIM:
            raise SlamError(f"{name} centres in {path} have shape {centres.shape}, expected (words, 128)")
        if len(centres) != size:
            raise SlamError(f"{path} has a {len(centres)}-word {name} vocabulary but descriptors.{option} is "
                            f"{size}; set descriptors.{option}={len(centres)}")
    idf = arrays.get("bow_idf")
    if bow_centres is not None and idf is not None and len(idf) != len(bow_centres):
        raise SlamError(f"{path}: {len(bow_centres)} BoW words but {len(idf)} idf weights")
    log.info("vocabularies read from %s (VLAD: %s, BoW: %s)", path, vlad_centres is not None, bow_centres is not None)
    return vlad_centres, bow_centres, idf if bow_centres is not None else None


def _whitening(x: np.ndarray, pca_dim: Optional[int]) -> Optional[PcaWhitening]:
    if pca_dim is None:
        return None
    rows = int((np.abs(x).sum(axis=1) > 0).sum())
    dim = min(pca_dim, rows - 1, x.shape[1])
    if dim < 1:
        log.warning("descriptors.pca_dim=%d: only %d keyframes with a descriptor, whitening skipped", pca_dim, rows)
        return None
    if dim < pca_dim:
        log.warning("descriptors.pca_dim=%d reduced to %d (at most keyframes - 1 = %d, D = %d)", pca_dim, dim,
                    rows - 1, x.shape[1])
    return PcaWhitening.fit(x, dim)


# -- cache keys and files -------------------------------------------------------------------------
def _digest(payload: dict) -> str:
    return hashlib.blake2b(json.dumps(payload, sort_keys=True).encode(), digest_size=20).hexdigest()


def _file_digest(path: Optional[Path]) -> Optional[str]:
    if path is None:
        return None
    h = hashlib.blake2b(digest_size=20)
    with open(Path(path).expanduser(), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def keyframes_fingerprint(keyframes: Sequence[Keyframe]) -> str:
    """Hash of what identifies the keyframes for their descriptors: ids, timestamps and images
    (two synthetic runs can share ids and timestamps)."""
    h = hashlib.blake2b(digest_size=20)
    for kf in keyframes:
        rgb = np.ascontiguousarray(kf.rgb)
        h.update(f"{kf.id}:{kf.timestamp!r}:{rgb.shape}:{rgb.dtype};".encode())
        h.update(rgb.tobytes())
    return h.hexdigest()


def config_key(config: DescriptorConfig, fingerprint: str) -> str:
    """The cache key of a config for keyframes with :func:`keyframes_fingerprint` ``fingerprint``:
    it changes with any config field, the contents of the vocabulary / weights files, the
    keyframes and the versions of the libraries that compute the descriptors."""
    import sklearn

    payload = {
        "format": CACHE_FORMAT,
        "config": config.model_dump(mode="json"),
        "keyframes": fingerprint,
        "opencv": cv2.__version__,
        "sklearn": sklearn.__version__,
        "vocabulary_file": _file_digest(config.vocabulary_file),
    }
    if config.method == "cnn-gem":
        import torch

        payload["torch"] = torch.__version__
        payload["cnn_weights"] = _file_digest(config.cnn_weights)
    return _digest(payload)


def _split(flat: np.ndarray, offsets: np.ndarray) -> list[np.ndarray]:
    return [np.ascontiguousarray(flat[offsets[k]:offsets[k + 1]]) for k in range(len(offsets) - 1)]


def _save_descriptors(path: Path, d: KeyframeDescriptors, config: DescriptorConfig, fingerprint: str) -> None:
    offsets = np.cumsum([0] + [len(x) for x in d.local_descriptors]).astype(np.int64)
    meta = {"format": CACHE_FORMAT, "key": d.config_key, "method": d.method,
            "config": config.model_dump(mode="json"), "keyframes": fingerprint, "count": len(d)}
    arrays = dict(
        meta=np.array(json.dumps(meta)),
        global_descriptors=d.global_descriptors,
        offsets=offsets,
        local=np.concatenate(d.local_descriptors).astype(np.float32),
        keypoints=np.concatenate(d.keypoints).astype(np.float32),
        keyframe_ids=d.keyframe_ids,
        vlad_centres=d.vlad.centres,
        vlad_flags=np.array([d.vlad.intra_normalise, d.vlad.power_normalise]),
    )
    if d.has_bow:  # else a later run fits them again when it needs them
        arrays.update(words=np.concatenate(d.words).astype(np.int32), bow_centres=d.bow.centres, bow_idf=d.bow.idf)
    if d.pca is not None:
        arrays.update(pca_mean=d.pca.mean, pca_components=d.pca.components, pca_scale=d.pca.scale)
    with atomic_path(path) as tmp:
        np.savez(tmp, **arrays)
    log.info("descriptors cached in %s", path)


def _load_descriptors(path: Path, key: str, config: DescriptorConfig) -> Optional[KeyframeDescriptors]:
    """The cached descriptors at ``path`` if it exists and was made with ``key``, else None."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("key") != key:
                log.info("descriptor cache %s was made with another config or keyframes; rebuilding", path)
                return None
            offsets = data["offsets"]
            flags = data["vlad_flags"]
            pca = None
            if "pca_mean" in data.files:
                pca = PcaWhitening(data["pca_mean"], data["pca_components"], data["pca_scale"])
            return KeyframeDescriptors(
                method=meta["method"],
                global_descriptors=data["global_descriptors"],
                local_descriptors=_split(data["local"], offsets),
                keypoints=_split(data["keypoints"], offsets),
                vlad=VladEncoder(data["vlad_centres"], bool(flags[0]), bool(flags[1])),
                config_key=key,
                keyframe_ids=data["keyframe_ids"],
                pca=pca,
                bag=(BowVocabulary(data["bow_centres"], data["bow_idf"]), _split(data["words"], offsets))
                if "bow_centres" in data.files else None,
                bow_config=config,
            )
    except (OSError, KeyError, ValueError) as exc:
        log.warning("descriptor cache %s is unreadable (%s); rebuilding", path, exc)
        return None


def _log_cache_miss(cache_dir: Path, kind: str, config: DescriptorConfig, fingerprint: str) -> None:
    """Say why no cache entry fits: what the newest other entry in the folder differs in."""
    others = sorted(cache_dir.glob(f"{kind}-*.npz"), key=lambda p: p.stat().st_mtime, reverse=True)
    if not others:
        log.info("no descriptor cache in %s yet; computing", cache_dir)
        return
    try:
        with np.load(others[0], allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
    except (OSError, KeyError, ValueError):
        log.info("no descriptor cache for this config and keyframes in %s; computing", cache_dir)
        return
    mine = config.model_dump(mode="json")
    theirs = meta.get("config", {})
    changed = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
    reasons = []
    if changed:
        reasons.append("config fields " + ", ".join(changed))
    if meta.get("keyframes") != fingerprint:
        reasons.append("the keyframes")
    if not reasons:
        reasons.append("library versions or vocabulary / weights files")
    log.info("descriptor cache %s was made with other %s; computing anew", others[0].name, " and ".join(reasons))
