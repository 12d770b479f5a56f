"""Which rendered views of model A and model B show the same part of the scene (paper: FIM).

    rank_pairs(views_a, views_b, backend="sift", top_k=5, **opts) -> list[PairScore], best first

Backends (RETRIEVAL_BACKENDS, name -> callable(views_a, views_b, top_k, **opts)):

- "sift" (default, no weights): shortlist cross-model pairs by a cheap score (by default the
  number of putative matches among each view's strongest keypoints; or the cosine similarity of a
  global descriptor: mean-pooled RootSIFT or a colour histogram), then match the shortlisted pairs
  fully (mutual NN + ratio test + fundamental-matrix RANSAC). Score = number of verified matches;
  the verified matches are kept on the PairScore for the coarse stage.
- "dinov2" (the paper's choice): a DINOv2 image embedding per view (CLS token or mean patch token)
  from transformers' Dinov2Model loaded with from_pretrained(model); score = cosine similarity.

Each pair's score depends only on that pair. Ties are broken deterministically (by the secondary
score, then by i, then by j).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np

from .matching import Features, Matches, extract_features, match_features, verify_matches
from .views import View

__all__ = ["PairScore", "RETRIEVAL_BACKENDS", "rank_pairs", "shortlist_scores", "global_descriptors",
           "load_dinov2", "dinov2_embeddings"]


@dataclass
class PairScore:
    """One cross-model pair: views_a[i] and views_b[j].

    score: the backend's score (sift: number of verified matches; dinov2: cosine similarity).
    similarity: secondary score (sift: the cheap shortlist score, or the putative match count when
    every pair was matched; dinov2: = score), used to break ties.
    matches: sift only, the verified matches (indices into extract_features(views_a[i]) and
    extract_features(views_b[j]) with `feature_opts`), for the coarse stage to reuse.
    """

    i: int
    j: int
    score: float
    similarity: float = float("nan")
    matches: Matches | None = None
    backend: str = ""
    feature_opts: dict | None = None  # the options the matches' features were extracted with

    @property
    def n_matches(self) -> int:
        return 0 if self.matches is None else len(self.matches)


def _sort(pairs: list[PairScore]) -> list[PairScore]:
    def key(p):  # scores rounded so float noise in equal embeddings cannot reorder true ties
        sim = round(p.similarity, 6) if np.isfinite(p.similarity) else -np.inf
        return (-round(p.score, 6), -sim, p.i, p.j)
    return sorted(pairs, key=key)


# --- cheap global descriptors --------------------------------------------------------------------

def _color_hist(view: View, bins: int = 8, alpha_min: float = 0.9) -> np.ndarray:
    """Joint RGB histogram of the opaque pixels, square-rooted (Hellinger) and L2-normalised."""
    rgb = np.clip(np.asarray(view.rgb, np.float32), 0, 1)
    m = np.asarray(view.alpha) > alpha_min
    px = rgb[m]
    if len(px) == 0:
        return np.zeros(bins ** 3, np.float32)
    q = np.minimum((px * bins).astype(np.int64), bins - 1)
    h = np.bincount(q[:, 0] * bins * bins + q[:, 1] * bins + q[:, 2], minlength=bins ** 3).astype(np.float64)
    h = np.sqrt(h / h.sum())
    return (h / max(np.linalg.norm(h), 1e-12)).astype(np.float32)


def global_descriptors(views: Sequence[View], kind: str = "rootsift", *, feature_opts: dict | None = None) -> np.ndarray:
    """(N, D) L2-normalised global descriptors: "rootsift" (mean-pooled RootSIFT), "color"
    (RGB histogram), or "rootsift+color" (both, concatenated with equal weight)."""
    kinds = {"rootsift", "color", "rootsift+color"}
    if kind not in kinds:
        raise ValueError(f"unknown global descriptor {kind!r} (choose from {', '.join(sorted(kinds))})")
    parts = []
    if "rootsift" in kind:
        parts.append(np.stack([extract_features(v, **(feature_opts or {})).global_descriptor() for v in views]))
    if "color" in kind:
        parts.append(np.stack([_color_hist(v) for v in views]))
    g = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def _shortlist(sim: np.ndarray, n: int) -> list[tuple[int, int]]:
    """Indices of the n most similar pairs, deterministic order (similarity, then i, then j)."""
    na, nb = sim.shape
    ii, jj = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    order = np.lexsort((jj.ravel(), ii.ravel(), -sim.ravel()))
    return [(int(ii.ravel()[k]), int(jj.ravel()[k])) for k in order[:n]]


# --- backends ------------------------------------------------------------------------------------

def _strongest(f: Features, n: int) -> Features:
    """The n strongest keypoints (features are stored strongest first)."""
    if len(f) <= n:
        return f
    return Features(f.keypoints[:n], f.descriptors[:n], f.sizes[:n], f.responses[:n], f.image_size, f.backend)


def shortlist_scores(views_a: Sequence[View], views_b: Sequence[View], kind: str = "putative", *,
                     feature_opts: dict | None = None, n_strongest: int = 128, ratio: float = 0.8) -> np.ndarray:
    """(len(views_a), len(views_b)) cheap pair scores used to choose which pairs to match fully.

    kind: "putative" (default): number of mutual ratio-test matches among each view's n_strongest
    keypoints (no geometric verification; ~n_strongest^2 work per pair). "rootsift", "color",
    "rootsift+color": cosine similarity of global descriptors (see global_descriptors); cheaper
    but much less discriminative on scenes whose views all look alike statistically.
    """
    if kind == "putative":
        fa = [_strongest(extract_features(v, **(feature_opts or {})), n_strongest) for v in views_a]
        fb = [_strongest(extract_features(v, **(feature_opts or {})), n_strongest) for v in views_b]
        return np.array([[len(match_features(a, b, ratio=ratio)) for b in fb] for a in fa], np.float64).reshape(
            len(fa), len(fb))
    ga = global_descriptors(views_a, kind, feature_opts=feature_opts)
    gb = global_descriptors(views_b, kind, feature_opts=feature_opts)
    return (ga @ gb.T).astype(np.float64)


def _rank_sift(views_a, views_b, top_k, *, shortlist: int | None = None, shortlist_kind: str = "putative",
               n_strongest: int = 128, ratio: float = 0.8, feature_opts: dict | None = None,
               verify_opts: dict | None = None, min_matches: int = 8) -> list[PairScore]:
    """score = number of fundamental-matrix-verified SIFT matches (0 if fewer than min_matches)."""
    kinds = ("putative", "rootsift", "color", "rootsift+color")
    if shortlist_kind not in kinds:
        raise ValueError(f"unknown shortlist_kind {shortlist_kind!r} (choose from {', '.join(kinds)})")
    feature_opts = dict(feature_opts or {})
    n_all = len(views_a) * len(views_b)
    if shortlist is None:
        shortlist = n_all if top_k is None else 4 * top_k
    shortlist = min(max(int(shortlist), top_k or 0), n_all)
    match_all = shortlist == n_all
    if match_all and shortlist_kind == "putative":  # no shortlist needed; the full putative count breaks ties
        cheap = None
        cands = [(i, j) for i in range(len(views_a)) for j in range(len(views_b))]
    else:
        cheap = shortlist_scores(views_a, views_b, shortlist_kind, feature_opts=feature_opts,
                                 n_strongest=n_strongest, ratio=ratio)
        cands = _shortlist(cheap, shortlist)
    vopts = {"min_matches": min_matches, **(verify_opts or {})}
    out = []
    for i, j in cands:
        fa: Features = extract_features(views_a[i], **feature_opts)
        fb: Features = extract_features(views_b[j], **feature_opts)
        putative = match_features(fa, fb, ratio=ratio)
        m = verify_matches(fa, fb, putative, **vopts)
        secondary = float(len(putative)) if cheap is None else float(cheap[i, j])
        out.append(PairScore(i, j, float(len(m)), secondary, m, "sift", feature_opts))
    return _sort(out)


_DINO_CACHE: dict = {}


def load_dinov2(model: str | os.PathLike = "facebook/dinov2-small", *, device: str = "cpu"):
    """(Dinov2Model in eval mode, image mean, image std) from a local folder or a hub id.

    Only transformers' from_pretrained is used, so a folder written by save_pretrained works
    offline (HF_HUB_OFFLINE=1). Cached per (model, device).
    """
    try:
        from transformers import Dinov2Model
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the dinov2 retrieval backend needs transformers: pip install 'photoreg[dinov2]' "
                          "(or pip install --no-deps transformers huggingface_hub safetensors tokenizers)") from e
    key = (str(model), str(device))
    if key not in _DINO_CACHE:
        net = Dinov2Model.from_pretrained(str(model)).to(device).eval()
        mean, std = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]  # ImageNet, what DINOv2 uses
        cfg = os.path.join(str(model), "preprocessor_config.json")
        if os.path.isfile(cfg):
            with open(cfg) as f:
                pc = json.load(f)
            mean, std = pc.get("image_mean", mean), pc.get("image_std", std)
        _DINO_CACHE[key] = (net, np.asarray(mean, np.float32), np.asarray(std, np.float32))
    return _DINO_CACHE[key]


def dinov2_embeddings(views: Sequence[View], *, model: str | os.PathLike = "facebook/dinov2-small",
                      pooling: str = "cls", image_size: int = 224, device: str = "cpu",
                      batch_size: int = 8, mask_background: bool = True) -> np.ndarray:
    """(N, D) L2-normalised DINOv2 embeddings.

    Each view is resized (aspect kept, no crop) so its short side is about `image_size` and both
    sides are multiples of the patch size; positional embeddings are interpolated. pooling: "cls"
    (CLS token), "mean" (mean patch token) or "cls+mean" (concatenated, as DINOv2's linear probes).
    """
    import torch

    poolings = {"cls", "mean", "cls+mean"}
    if pooling not in poolings:
        raise ValueError(f"unknown dinov2 pooling {pooling!r} (choose from {', '.join(sorted(poolings))})")
    net, mean, std = load_dinov2(model, device=device)
    p = int(net.config.patch_size)
    out = []
    batch: list[np.ndarray] = []

    def flush():
        x = torch.from_numpy(np.stack(batch)).permute(0, 3, 1, 2).to(device)
        with torch.no_grad():
            h = net(pixel_values=x).last_hidden_state  # (B, 1 + n_patches, D)
        cls, patches = h[:, 0], h[:, 1:].mean(1)
        e = {"cls": cls, "mean": patches, "cls+mean": torch.cat([cls, patches], 1)}[pooling]
        out.append(e.float().cpu().numpy())
        batch.clear()

    shape = None
    for v in views:
        rgb = np.clip(np.asarray(v.rgb, np.float32), 0, 1)
        if mask_background:
            rgb = rgb * (np.asarray(v.alpha, np.float32)[..., None] > 0.5)
        H, W = rgb.shape[:2]
        s = image_size / min(H, W)
        size = (max(p, round(W * s / p) * p), max(p, round(H * s / p) * p))
        x = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        x = (x - mean) / std
        if shape is not None and x.shape != shape and batch:
            flush()
        shape = x.shape
        batch.append(x.astype(np.float32))
        if len(batch) >= batch_size:
            flush()
    if batch:
        flush()
    e = np.concatenate(out, 0) if out else np.zeros((0, 1), np.float32)
    return e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)


def _rank_dinov2(views_a, views_b, top_k, **opts) -> list[PairScore]:
    """score = cosine similarity of DINOv2 embeddings (paper: argmax cos(v1, v2))."""
    ea = dinov2_embeddings(views_a, **opts)
    eb = dinov2_embeddings(views_b, **opts)
    sim = ea @ eb.T
    out = [PairScore(i, j, float(sim[i, j]), float(sim[i, j]), None, "dinov2")
           for i in range(len(views_a)) for j in range(len(views_b))]
    return _sort(out)


RETRIEVAL_BACKENDS: dict[str, Callable[..., list[PairScore]]] = {"sift": _rank_sift, "dinov2": _rank_dinov2}


def rank_pairs(views_a: Sequence[View], views_b: Sequence[View], backend: str = "sift",
               top_k: int | None = 5, **opts) -> list[PairScore]:
    """Cross-model view pairs, best first; at most top_k of them (None: no limit).

    opts go to the backend:
      sift: shortlist (how many pairs, chosen by the cheap shortlist score, are matched fully;
        default 4 * top_k, or every pair when top_k is None), shortlist_kind ("putative",
        "rootsift", "color", "rootsift+color"; see shortlist_scores), n_strongest, ratio,
        feature_opts (extract_features options), verify_opts (verify_matches options), min_matches.
      dinov2: model (folder or hub id, default facebook/dinov2-small), pooling ("cls", "mean",
        "cls+mean"), image_size, device, batch_size, mask_background.
    """
    try:
        fn = RETRIEVAL_BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown retrieval backend {backend!r} (choose from "
                         f"{', '.join(sorted(RETRIEVAL_BACKENDS))})") from None
    if top_k is not None and top_k < 1:
        raise ValueError(f"top_k must be positive or None, got {top_k}")
    if len(views_a) == 0 or len(views_b) == 0:
        return []
    ranked = fn(list(views_a), list(views_b), top_k, **opts)
    return ranked if top_k is None else ranked[:top_k]
