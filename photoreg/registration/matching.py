"""Local features on rendered views, and verified matches between two views.

Stage interface (swappable backends):

    extract_features(view, backend="sift", **opts) -> Features      (cached per view)
    match_features(fa, fb, ratio=0.8) -> Matches                     (mutual NN + Lowe ratio)
    verify_matches(fa, fb, matches, ...) -> Matches                  (fundamental-matrix RANSAC)
    match_views(view_a, view_b, ...) -> Matches                      (all three, verified)

Keypoint coordinates in `Features.keypoints` follow OpenCV's convention (pixel centres at integers);
`Features.uv` gives photoreg's convention (pixel (row i, col j) centred at (j + 0.5, i + 0.5)), which
is what `Camera.unproject` expects.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from .views import View

__all__ = [
    "Features",
    "Matches",
    "FEATURE_BACKENDS",
    "extract_features",
    "match_features",
    "verify_matches",
    "match_views",
    "valid_mask",
    "to_gray_uint8",
    "clear_feature_cache",
]


@dataclass
class Features:
    """Keypoints and descriptors of one view.

    keypoints: (N, 2) float32 (x, y), OpenCV pixel convention (centre of pixel (0, 0) is (0, 0)).
    descriptors: (N, D) float32, L2-normalised (RootSIFT for the sift backend).
    sizes: (N,) float32 keypoint diameters in pixels; responses: (N,) detector responses.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    sizes: np.ndarray
    responses: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    backend: str = "sift"

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    @property
    def uv(self) -> np.ndarray:
        """Keypoints in photoreg's pixel convention (for Camera.unproject)."""
        return self.keypoints.astype(np.float64) + 0.5

    def global_descriptor(self) -> np.ndarray:
        """Mean-pooled descriptor, L2-normalised (zeros when there are no keypoints)."""
        if len(self) == 0:
            return np.zeros(self.descriptors.shape[1] if self.descriptors.ndim == 2 else 128, np.float32)
        g = self.descriptors.mean(0)
        n = float(np.linalg.norm(g))
        return (g / n).astype(np.float32) if n > 0 else g.astype(np.float32)


@dataclass
class Matches:
    """Index pairs into two Features: pairs[:, 0] into A's keypoints, pairs[:, 1] into B's.

    ratio: (K,) Lowe ratio of each match (best / second-best descriptor distance; lower is more
    distinctive). verified: whether geometric verification was run on these matches.
    """

    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    ratio: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    verified: bool = False
    n_putative: int = 0  # matches before verification

    def __len__(self) -> int:
        return int(self.pairs.shape[0])

    def subset(self, mask) -> "Matches":
        return Matches(self.pairs[mask], self.ratio[mask], self.verified, self.n_putative)


# --- image helpers -------------------------------------------------------------------------------

def to_gray_uint8(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1] -> (H, W) uint8 gray."""
    rgb = np.asarray(rgb, dtype=np.float32)
    u8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(u8), cv2.COLOR_RGB2GRAY)


def valid_mask(view: View, *, alpha_min: float = 0.9, erode: int = 1) -> np.ndarray:
    """uint8 mask (255 = usable) where the model rendered something opaque with a depth.

    `erode` pixels are removed along the silhouette so keypoints do not sit on the border between
    the model and the empty background.
    """
    alpha = np.asarray(view.alpha, dtype=np.float32)
    depth = np.asarray(view.depth, dtype=np.float32)
    m = ((alpha > alpha_min) & (depth > 0) & np.isfinite(depth)).astype(np.uint8) * 255
    if erode > 0:
        m = cv2.erode(m, np.ones((2 * erode + 1, 2 * erode + 1), np.uint8), borderValue=0)
    return m


# --- feature backends ----------------------------------------------------------------------------

def _sift_features(view: View, *, n_features: int = 4000, contrast_threshold: float = 0.02,
                   edge_threshold: float = 10.0, sigma: float = 1.6, n_octave_layers: int = 3,
                   alpha_min: float = 0.9, erode: int = 1, upscale: float = 1.0,
                   root: bool = True) -> Features:
    """OpenCV SIFT on the gray render, keypoints restricted to valid_mask(); RootSIFT descriptors.

    `upscale` > 1 detects on an enlarged image (more keypoints on tiny renders); keypoints are
    mapped back to the original pixel grid.
    """
    gray = to_gray_uint8(view.rgb)
    mask = valid_mask(view, alpha_min=alpha_min, erode=erode)
    H, W = gray.shape
    if upscale != 1.0:
        size = (max(1, round(W * upscale)), max(1, round(H * upscale)))
        gray_d = cv2.resize(gray, size, interpolation=cv2.INTER_LINEAR)
        mask_d = cv2.resize(mask, size, interpolation=cv2.INTER_NEAREST)
    else:
        gray_d, mask_d = gray, mask
    sift = cv2.SIFT_create(nfeatures=int(n_features), nOctaveLayers=int(n_octave_layers),
                           contrastThreshold=float(contrast_threshold),
                           edgeThreshold=float(edge_threshold), sigma=float(sigma))
    kps, desc = sift.detectAndCompute(gray_d, mask_d)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                        np.zeros(0, np.float32), np.zeros(0, np.float32), (W, H))
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    if upscale != 1.0:
        sx, sy = gray_d.shape[1] / W, gray_d.shape[0] / H
        # OpenCV convention: pixel centres at integers, so map through the pixel-edge frame
        xy = np.stack([(xy[:, 0] + 0.5) / sx - 0.5, (xy[:, 1] + 0.5) / sy - 0.5], axis=1)
    # keep only keypoints whose own pixel is valid in the original mask (resizing may blur it)
    ij = np.clip(np.rint(xy).astype(np.int64), 0, [W - 1, H - 1])
    keep = mask[ij[:, 1], ij[:, 0]] > 0
    desc = desc.astype(np.float32)
    if root:  # RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root => L2-unit
        desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
    else:
        desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    sizes = np.array([k.size for k in kps], np.float32) / (upscale if upscale != 1.0 else 1.0)
    resp = np.array([k.response for k in kps], np.float32)
    # deterministic order: by response, then position
    order = np.lexsort((xy[:, 0], xy[:, 1], -resp))
    order = order[keep[order]]
    return Features(xy[order].astype(np.float32), desc[order], sizes[order], resp[order], (W, H), "sift")


FEATURE_BACKENDS: dict[str, Callable[..., Features]] = {"sift": _sift_features}

# cache: id(view) -> (weakref to view, id(view.rgb), {key: Features})
_CACHE: dict[int, tuple] = {}


def clear_feature_cache() -> None:
    _CACHE.clear()


def _backend(name: str, registry: dict, what: str):
    try:
        return registry[name]
    except KeyError:
        raise ValueError(f"unknown {what} backend {name!r} (choose from {', '.join(sorted(registry))})") from None


def extract_features(view: View, backend: str = "sift", *, cache: bool = True, **opts) -> Features:
    """Features of one view, computed once per (view, backend, options) and cached."""
    fn = _backend(backend, FEATURE_BACKENDS, "feature")
    if not cache:
        return fn(view, **opts)
    key = (backend, tuple(sorted(opts.items())))
    entry = _CACHE.get(id(view))
    if entry is not None:
        ref, rgb_id, store = entry
        if ref() is not view or rgb_id != id(view.rgb):  # stale id reuse, or the image was replaced
            entry = None
    if entry is None:
        store = {}
        vid = id(view)
        try:
            ref = weakref.ref(view, lambda _r, vid=vid: _CACHE.pop(vid, None))
        except TypeError:  # not weak-referenceable: do not cache
            return fn(view, **opts)
        _CACHE[vid] = (ref, id(view.rgb), store)
    else:
        store = entry[2]
    if key not in store:
        store[key] = fn(view, **opts)
    return store[key]


# --- matching ------------------------------------------------------------------------------------

def _gram(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b.T. Small products go through OpenCV's single-threaded gemm: a multithreaded BLAS on
    busy shared cores can spend ~10 ms of thread hand-off on a 128 x 128 product."""
    if a.shape[0] * b.shape[0] <= 250_000:
        return cv2.gemm(np.ascontiguousarray(a), np.ascontiguousarray(b), 1.0, None, 0.0, flags=cv2.GEMM_2_T)
    return a @ b.T


def match_features(fa: Features, fb: Features, ratio: float = 0.8, *, mutual: bool = True) -> Matches:
    """Putative matches: nearest neighbours in descriptor space that pass Lowe's ratio test
    (best / second-best distance < ratio, in both directions when `mutual`) and, if `mutual`,
    are each other's nearest neighbour."""
    na, nb = len(fa), len(fb)
    if na < 2 or nb < 2:
        return Matches()
    da, db = fa.descriptors.astype(np.float32), fb.descriptors.astype(np.float32)
    # squared Euclidean distance for unit vectors: 2 - 2 cos
    d2 = np.maximum(2.0 - 2.0 * _gram(da, db), 0.0)
    d = np.sqrt(d2)
    ab2 = np.argpartition(d, 1, axis=1)[:, :2]  # two smallest per row (unordered)
    rows = np.arange(na)
    v0, v1 = d[rows, ab2[:, 0]], d[rows, ab2[:, 1]]
    nn_ab = np.where(v0 <= v1, ab2[:, 0], ab2[:, 1])
    best_ab, second_ab = np.minimum(v0, v1), np.maximum(v0, v1)
    r_ab = best_ab / np.maximum(second_ab, 1e-12)
    keep = r_ab < ratio
    if mutual:
        ba2 = np.argpartition(d, 1, axis=0)[:2, :]
        cols = np.arange(nb)
        w0, w1 = d[ba2[0], cols], d[ba2[1], cols]
        nn_ba = np.where(w0 <= w1, ba2[0], ba2[1])
        r_ba = np.minimum(w0, w1) / np.maximum(np.maximum(w0, w1), 1e-12)
        keep &= nn_ba[nn_ab] == rows
        keep &= r_ba[nn_ab] < ratio
    ia = np.nonzero(keep)[0]
    pairs = np.stack([ia, nn_ab[ia]], axis=1).astype(np.int64)
    return Matches(pairs, r_ab[ia].astype(np.float32), False, len(pairs))


def verify_matches(fa: Features, fb: Features, matches: Matches, *, method: str = "magsac",
                   threshold: float = 1.0, confidence: float = 0.999, max_iters: int = 10000,
                   min_matches: int = 8, seed: int = 0) -> Matches:
    """Keep the matches consistent with one fundamental matrix (epipolar geometry).

    `threshold` is the epipolar distance in pixels. `method`: "magsac" (cv2.USAC_MAGSAC) or
    "ransac" (cv2.FM_RANSAC). Fewer than `min_matches` putative or surviving matches -> empty.
    """
    methods = {"magsac": cv2.USAC_MAGSAC, "ransac": cv2.FM_RANSAC}
    flag = _backend(method, methods, "geometric verification")
    n = len(matches)
    empty = Matches(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), True, n)
    if n < max(8, min_matches):
        return empty
    pa = fa.keypoints[matches.pairs[:, 0]].astype(np.float64)
    pb = fb.keypoints[matches.pairs[:, 1]].astype(np.float64)
    cv2.setRNGSeed(int(seed))
    try:
        F, inl = cv2.findFundamentalMat(pa, pb, flag, float(threshold), float(confidence), int(max_iters))
    except cv2.error:
        return empty
    if F is None or inl is None:
        return empty
    keep = inl.ravel().astype(bool)
    if int(keep.sum()) < min_matches:
        return empty
    out = matches.subset(keep)
    out.verified = True
    out.n_putative = n
    return out


def match_views(view_a: View, view_b: View, *, ratio: float = 0.8, feature_backend: str = "sift",
                feature_opts: dict | None = None, verify: bool = True, **verify_opts) -> Matches:
    """Features of both views (cached), putative matches, then geometric verification."""
    fa = extract_features(view_a, feature_backend, **(feature_opts or {}))
    fb = extract_features(view_b, feature_backend, **(feature_opts or {}))
    m = match_features(fa, fb, ratio=ratio)
    return verify_matches(fa, fb, m, **verify_opts) if verify else m
