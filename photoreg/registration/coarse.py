"""Coarse Sim(3) between two models from rendered view pairs (paper: coarse registration + scale).

    estimate_coarse(views_a, views_b, pairs, backend="keypoints", **opts) -> CoarseResult

The transform maps model B's world coordinates into model A's: x_A = s R x_B + t.

Backends (COARSE_BACKENDS, name -> callable(views_a, views_b, pairs, **opts)):

- "keypoints" (default, no weights): for each ranked pair, the verified keypoint matches are lifted
  to 3D with each model's own rendered depth and camera; the pooled 3D-3D correspondences give the
  Sim(3) by RANSAC + weighted Umeyama. Metric in both models by construction, so scale comes free.
- "dust3r": the paper's path. DUSt3R (or MASt3R) on the best pair gives the relative camera pose
  (up to scale), depth and confidence maps; the scale comes from the confidence-weighted depth
  ratio against the rendered depths (`depth_ratio_scale`), and the transforms are chained as
  [G2]_o1 = (T_o1^c1)^-1 . T_c2^c1 . T_o2^c2 ([G2]_o2). Needs the user's checkout and checkpoint.

A result with `transform is None` means the stage could not find a trustworthy estimate; the
reason is in `message`. It never returns a guess it could not verify.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError
from ..geometry.sim3 import Sim3, ransac_sim3
from .matching import Matches, extract_features, match_features, verify_matches
from .retrieval import PairScore
from .scale import _depth_ratio_sum, depth_ratio_scale  # noqa: F401  (the paper's estimator)
from .views import View

__all__ = ["CoarseResult", "COARSE_BACKENDS", "estimate_coarse", "depth_ratio_scale", "sample_depth",
           "pair_correspondences", "camera_sim3"]


@dataclass
class CoarseResult:
    """Outcome of the coarse stage.

    transform: B -> A Sim(3), or None on failure (see `message`).
    src_b (M, 3) / dst_a (M, 3): the 3D correspondences (B's world, A's world) the estimate used;
    inliers (M,) bool; weights (M,); pair_ids (M,) index into `pairs_used` of each correspondence.
    rmse: inlier residual |T(src_b) - dst_a| (root mean square) in A's units; threshold: the
    inlier distance used, in A's units.
    """

    transform: Sim3 | None
    n_correspondences: int
    n_inliers: int
    inlier_ratio: float
    rmse: float
    pairs_used: list[tuple[int, int]]
    src_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    dst_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pair_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    threshold: float = float("nan")
    backend: str = ""
    message: str = ""
    details: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.transform is not None

    def summary(self) -> dict:
        """JSON-friendly summary (no arrays)."""
        return {
            "backend": self.backend,
            "ok": self.ok,
            "transform": None if self.transform is None else self.transform.to_dict(),
            "n_correspondences": self.n_correspondences,
            "n_inliers": self.n_inliers,
            "inlier_ratio": self.inlier_ratio,
            "rmse": self.rmse,
            "threshold": self.threshold,
            "pairs_used": [list(p) for p in self.pairs_used],
            "message": self.message,
        }


# --- helpers -------------------------------------------------------------------------------------

def camera_sim3(camera: Camera) -> Sim3:
    """The camera's world-to-camera transform as a Sim3 (scale 1): x_cam = R x_world + t."""
    return Sim3(torch.tensor(1.0, dtype=torch.float64), camera.R, camera.t)


def sample_depth(view: View, uv: np.ndarray, *, alpha_min: float = 0.9,
                 max_depth_ratio: float = 1.05) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear depth at pixel positions uv (N, 2) in photoreg's convention (pixel centres at
    j + 0.5, i + 0.5). Returns (depth (N,), valid (N,) bool).

    A sample is rejected when its 3x3 neighbourhood (around the nearest pixel) leaves the image,
    has a pixel with alpha < alpha_min or no depth, or spans a depth discontinuity
    (max / min depth over the neighbourhood > max_depth_ratio).
    """
    depth = np.asarray(view.depth, np.float64)
    alpha = np.asarray(view.alpha, np.float64)
    H, W = depth.shape
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    n = len(uv)
    out = np.zeros(n)
    if n == 0:
        return out, np.zeros(0, bool)
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5  # index space (pixel centres at integers)
    xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    valid = (xi >= 1) & (xi <= W - 2) & (yi >= 1) & (yi <= H - 2) & np.isfinite(x) & np.isfinite(y)
    xi_c, yi_c = np.clip(xi, 1, max(W - 2, 1)), np.clip(yi, 1, max(H - 2, 1))
    d_nb = np.stack([depth[np.clip(yi_c + dy, 0, H - 1), np.clip(xi_c + dx, 0, W - 1)]
                     for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 1)
    a_nb = np.stack([alpha[np.clip(yi_c + dy, 0, H - 1), np.clip(xi_c + dx, 0, W - 1)]
                     for dy in (-1, 0, 1) for dx in (-1, 0, 1)], 1)
    dmin, dmax = d_nb.min(1), d_nb.max(1)
    valid &= (a_nb.min(1) >= alpha_min) & (dmin > 0) & np.isfinite(d_nb).all(1)
    valid &= dmax <= max_depth_ratio * np.maximum(dmin, 1e-300)
    # bilinear (its 2x2 support lies inside the 3x3 neighbourhood checked above)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    x0c, y0c = np.clip(x0, 0, W - 1), np.clip(y0, 0, H - 1)
    x1c, y1c = np.clip(x0 + 1, 0, W - 1), np.clip(y0 + 1, 0, H - 1)
    d = ((1 - fx) * (1 - fy) * depth[y0c, x0c] + fx * (1 - fy) * depth[y0c, x1c]
         + (1 - fx) * fy * depth[y1c, x0c] + fx * fy * depth[y1c, x1c])
    out[valid] = d[valid]
    return out, valid


def pair_correspondences(view_a: View, view_b: View, fa, fb, matches: Matches, *, alpha_min: float = 0.9,
                         max_depth_ratio: float = 1.05):
    """Lift matched keypoints of one pair to 3D: (src_b (K, 3) in B's world, dst_a (K, 3) in A's
    world, depth_a (K,), keep (len(matches),) bool, ratio (K,))."""
    ia, ib = matches.pairs[:, 0], matches.pairs[:, 1]
    uv_a, uv_b = fa.uv[ia], fb.uv[ib]
    da, va = sample_depth(view_a, uv_a, alpha_min=alpha_min, max_depth_ratio=max_depth_ratio)
    db, vb = sample_depth(view_b, uv_b, alpha_min=alpha_min, max_depth_ratio=max_depth_ratio)
    keep = va & vb
    pa = view_a.camera.unproject(torch.from_numpy(uv_a[keep]), torch.from_numpy(da[keep])).numpy()
    pb = view_b.camera.unproject(torch.from_numpy(uv_b[keep]), torch.from_numpy(db[keep])).numpy()
    return pb, pa, da[keep], keep, matches.ratio[keep]


def _as_pairs(pairs) -> list[tuple[int, int, Matches | None, dict | None]]:
    out = []
    for p in pairs:
        if isinstance(p, PairScore):
            out.append((p.i, p.j, p.matches, p.feature_opts))
        else:
            i, j = p
            out.append((int(i), int(j), None, None))
    return out


def _failure(backend, message, pairs_used, **kw) -> CoarseResult:
    base = dict(transform=None, n_correspondences=0, n_inliers=0, inlier_ratio=0.0, rmse=float("nan"),
                pairs_used=pairs_used, backend=backend, message=message)
    base.update(kw)
    return CoarseResult(**base)


def _degenerate(points: np.ndarray, min_spread: float = 0.01) -> bool:
    """True if the points are (nearly) collinear: a Sim(3) would not be determined."""
    if len(points) < 3:
        return True
    c = points - points.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    return not (sv[0] > 0 and sv[1] / sv[0] > min_spread)


# --- keypoints backend ---------------------------------------------------------------------------

def _coarse_keypoints(views_a: Sequence[View], views_b: Sequence[View], pairs, *, top_k: int | None = 5,
                      threshold_frac: float = 0.03, min_inliers: int = 12, min_inlier_ratio: float = 0.2,
                      iterations: int = 2000, seed: int = 0, alpha_min: float = 0.9,
                      max_depth_ratio: float = 1.05, weighting: str = "uniform", ratio: float = 0.8,
                      feature_opts: dict | None = None, verify_opts: dict | None = None,
                      min_pair_matches: int = 8) -> CoarseResult:
    """Keypoint matches of the top_k pairs, lifted to 3D with rendered depth, pooled, then
    ransac_sim3 with threshold = threshold_frac * median depth of A's matched points.

    weighting: "uniform", or "ratio" (weight 1 - Lowe ratio: distinctive matches count more).
    Pairs without matches (e.g. from the dinov2 retrieval backend) are matched here with SIFT.
    Fails (transform None) with fewer than min_inliers inliers, an inlier ratio below
    min_inlier_ratio, or (near-)collinear inliers.
    """
    weightings = {"uniform", "ratio"}
    if weighting not in weightings:
        raise ValueError(f"unknown weighting {weighting!r} (choose from {', '.join(sorted(weightings))})")
    plist = _as_pairs(pairs)
    if top_k is not None:
        plist = plist[:top_k]
    used, srcs, dsts, depths, wts, pids = [], [], [], [], [], []
    per_pair = []
    for i, j, m, fopts in plist:
        fopts = dict(feature_opts or {}) if fopts is None else fopts
        fa = extract_features(views_a[i], **fopts)
        fb = extract_features(views_b[j], **fopts)
        if m is None:
            m = verify_matches(fa, fb, match_features(fa, fb, ratio=ratio),
                               **{"min_matches": min_pair_matches, **(verify_opts or {})})
        if len(m) < min_pair_matches:
            per_pair.append({"pair": (i, j), "matches": len(m), "lifted": 0})
            continue
        pb, pa, da, keep, r = pair_correspondences(views_a[i], views_b[j], fa, fb, m, alpha_min=alpha_min,
                                                   max_depth_ratio=max_depth_ratio)
        per_pair.append({"pair": (i, j), "matches": len(m), "lifted": int(keep.sum())})
        if len(pa) == 0:
            continue
        used.append((i, j))
        srcs.append(pb)
        dsts.append(pa)
        depths.append(da)
        wts.append(np.ones(len(pa)) if weighting == "uniform" else np.clip(1.0 - r.astype(np.float64), 0.05, 1.0))
        pids.append(np.full(len(pa), len(used) - 1, np.int64))
    details = {"per_pair": per_pair}
    if not srcs:
        return _failure("keypoints", "no pair had enough verified, depth-valid keypoint matches",
                        [], details=details)
    src = np.concatenate(srcs)
    dst = np.concatenate(dsts)
    w = np.concatenate(wts)
    pid = np.concatenate(pids)
    n = len(src)
    threshold = float(threshold_frac * np.median(np.concatenate(depths)))
    common = dict(n_correspondences=n, src_b=src, dst_a=dst, weights=w, pair_ids=pid, threshold=threshold,
                  details=details, inliers=np.zeros(n, bool))
    if n < min_inliers:
        return _failure("keypoints", f"only {n} 3D correspondences (need at least {min_inliers})", used, **common)
    T, mask = ransac_sim3(torch.from_numpy(src), torch.from_numpy(dst), threshold,
                          weights=torch.from_numpy(w), iterations=iterations, seed=seed,
                          min_inliers=min_inliers)
    mask = mask.numpy().astype(bool)
    n_in = int(mask.sum())
    common.update(inliers=mask, n_inliers=n_in, inlier_ratio=n_in / n)
    if T is None or n_in < min_inliers:
        return _failure("keypoints", f"RANSAC found {n_in} inliers (need at least {min_inliers})", used, **common)
    if n_in / n < min_inlier_ratio:
        return _failure("keypoints", f"inlier ratio {n_in / n:.2f} below {min_inlier_ratio}", used, **common)
    if _degenerate(dst[mask]) or _degenerate(src[mask]):
        return _failure("keypoints", "inliers are (nearly) collinear: the transform is not determined",
                        used, **common)
    scale = float(T.scale)
    if not (math.isfinite(scale) and scale > 0) or not torch.isfinite(T.t).all():
        return _failure("keypoints", "degenerate transform estimate", used, **common)
    res = (T.apply(torch.from_numpy(src)).numpy() - dst)
    rmse = float(np.sqrt((res[mask] ** 2).sum(1).mean()))
    return CoarseResult(T, n, n_in, n_in / n, rmse, used, src, dst, mask, w, pid, threshold, "keypoints",
                        f"{n_in}/{n} inliers from {len(used)} pairs", details)


# --- dust3r backend ------------------------------------------------------------------------------

def _dust3r_crop_box(W: int, H: int, size: int, square_ok: bool = False):
    """DUSt3R's load_images geometry: (resized (W1, H1), crop (x0, y0, x1, y1))."""
    if size == 224:  # short side to 224, then a centred square crop
        s = 224 / min(W, H)
    else:  # long side to `size`, then a centred crop to multiples of 16
        s = size / max(W, H)
    W1, H1 = int(round(W * s)), int(round(H * s))
    cx, cy = W1 // 2, H1 // 2
    if size == 224:
        half = min(cx, cy)
        return (W1, H1), (cx - half, cy - half, cx + half, cy + half)
    halfw, halfh = ((2 * cx) // 16) * 8, ((2 * cy) // 16) * 8
    if not square_ok and W1 == H1:
        halfh = int(3 * halfw / 4)
    return (W1, H1), (cx - halfw, cy - halfh, cx + halfw, cy + halfh)


def _dust3r_input(view: View, idx: int, size: int, square_ok: bool, alpha_min: float):
    """(dust3r image dict, camera at the network resolution, rendered depth and validity there)."""
    H, W = view.depth.shape
    (W1, H1), (x0, y0, x1, y1) = _dust3r_crop_box(W, H, size, square_ok)
    interp = cv2.INTER_AREA if W1 < W else cv2.INTER_CUBIC
    rgb = cv2.resize(np.clip(np.asarray(view.rgb, np.float32), 0, 1), (W1, H1), interpolation=interp)
    rgb = np.clip(rgb[y0:y1, x0:x1], 0, 1)
    depth = cv2.resize(np.asarray(view.depth, np.float32), (W1, H1), interpolation=cv2.INTER_NEAREST)[y0:y1, x0:x1]
    alpha = cv2.resize(np.asarray(view.alpha, np.float32), (W1, H1), interpolation=cv2.INTER_LINEAR)[y0:y1, x0:x1]
    cam = view.camera.resized(W1, H1)
    cam = replace(cam, cx=cam.cx - x0, cy=cam.cy - y0, width=x1 - x0, height=y1 - y0)
    img = torch.from_numpy(rgb).permute(2, 0, 1)[None] * 2.0 - 1.0  # dust3r's ImgNorm: [-1, 1]
    d = {"img": img.float(), "true_shape": np.int32([[y1 - y0, x1 - x0]]), "idx": idx, "instance": str(idx)}
    return d, cam, depth.astype(np.float64), (alpha > alpha_min) & (depth > 0)


def _dust3r_import(repo, checkpoint, model_kind, device):
    missing = []
    if not repo:
        missing.append("repo= (path to a git checkout of naver/dust3r or naver/mast3r)")
    elif not os.path.isdir(repo):
        missing.append(f"repo={repo!r} (not a directory)")
    if not checkpoint:
        missing.append("checkpoint= (path to a model checkpoint, e.g. "
                       "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth)")
    elif not os.path.exists(checkpoint):
        missing.append(f"checkpoint={checkpoint!r} (file not found)")
    if missing:
        raise InputError(None, "the dust3r coarse backend needs " + "; ".join(missing)
                         + ". DUSt3R/MASt3R are not on PyPI (CC BY-NC-SA licence): clone the repository and "
                         "download a checkpoint yourself, or use backend='keypoints'.")
    repo = os.path.abspath(repo)
    for p in (os.path.join(repo, "dust3r"), repo):  # a mast3r checkout carries dust3r as a submodule
        if os.path.isdir(p) and p not in sys.path:
            sys.path.insert(0, p)
    if model_kind is None:
        model_kind = "mast3r" if "mast3r" in os.path.basename(str(checkpoint)).lower() else "dust3r"
    try:
        from dust3r.inference import inference, load_model
        if model_kind == "mast3r":
            from mast3r.model import AsymmetricMASt3R
    except ImportError as e:
        raise InputError(repo, f"cannot import {model_kind} from this checkout ({e}); is it a {model_kind} "
                         "checkout with its submodules (git clone --recursive) and requirements installed?") from e
    if model_kind == "mast3r":
        net = AsymmetricMASt3R.from_pretrained(checkpoint).to(device)
    elif model_kind == "dust3r":
        net = None
        if os.path.isfile(checkpoint):
            try:
                net = load_model(checkpoint, device, verbose=False)
            except TypeError:  # older checkouts: load_model(model_path, device)
                net = load_model(checkpoint, device)
        if net is None:
            from dust3r.model import AsymmetricCroCo3DStereo
            net = AsymmetricCroCo3DStereo.from_pretrained(checkpoint).to(device)
    else:
        raise ValueError(f"unknown model_kind {model_kind!r} (choose from dust3r, mast3r)")
    return inference, net.eval()


def _item(x, k: int) -> np.ndarray:
    """Pair k of a dust3r output field (a batched tensor, or a list when image shapes differ)."""
    v = x[k]
    if isinstance(v, torch.Tensor):
        v = v.detach().float().cpu().numpy()
    return np.asarray(v)


def _pnp(points_cam_ref: np.ndarray, cam: Camera, mask: np.ndarray, *, reproj: float, iterations: int,
         max_points: int = 20000):
    """Pose of `cam` relative to the reference camera frame from its pixels' 3D points.

    points_cam_ref (H, W, 3): each pixel's point in the reference camera frame (dust3r units).
    Returns (R, t, n_inliers) with x_cam = R x_ref + t, or None.
    """
    H, W = mask.shape
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    pix = np.stack([jj, ii], -1).astype(np.float64)  # OpenCV convention: pixel centres at integers
    obj = points_cam_ref[mask].astype(np.float64)
    img = pix[mask]
    if len(obj) > max_points:  # deterministic thinning: PnP does not need every pixel
        sel = np.linspace(0, len(obj) - 1, max_points).astype(np.int64)
        obj, img = obj[sel], img[sel]
    if len(obj) < 6:
        return None
    K = np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1]], np.float64)
    cv2.setRNGSeed(0)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=iterations,
                                             reprojectionError=reproj, flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < 6:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), len(inl)


def _coarse_dust3r(views_a: Sequence[View], views_b: Sequence[View], pairs, *, repo: str | None = None,
                   checkpoint: str | None = None, model_kind: str | None = None, device: str | None = None,
                   size: int = 512, square_ok: bool = False, min_conf: float = 3.0, alpha_min: float = 0.9,
                   pair_index: int = 0, pnp_reproj: float = 5.0, pnp_iterations: int = 100,
                   threshold_frac: float = 0.03, min_inlier_ratio: float = 0.2,
                   max_points: int = 5000) -> CoarseResult:
    """The paper's coarse registration on pairs[pair_index] (the best pair by default).

    Options: repo (checkout of naver/dust3r or naver/mast3r, added to sys.path), checkpoint (.pth
    file, or a hub id / folder for MASt3R), model_kind ("dust3r" or "mast3r"; guessed from the
    checkpoint name), device (default cuda when available), size (512 or 224, the network's
    resolution), min_conf (DUSt3R confidence threshold for PnP and scale pixels).

    The relative pose cam B -> cam A comes from PnP on the network's point map with the views' known
    intrinsics (DUSt3R's PairViewer does the same with estimated focals), in the direction the
    network is more confident in. Depth maps + confidences then give the scale (depth_ratio_scale),
    and T = (T_o1^c1)^-1 . T_c2^c1 . T_o2^c2 with T_c2^c1 = (s, R_rel, k_A t_rel) where k_A converts
    DUSt3R units to A's units (t_rel is only known up to DUSt3R's scale; the paper leaves that
    implicit).
    """
    plist = _as_pairs(pairs)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    inference, net = _dust3r_import(repo, checkpoint, model_kind, device)
    if not plist:
        return _failure("dust3r", "no view pair given", [])
    i, j = plist[min(pair_index, len(plist) - 1)][:2]
    va, vb = views_a[i], views_b[j]
    ia, cam_a, depth_a, valid_a = _dust3r_input(va, 0, size, square_ok, alpha_min)
    ib, cam_b, depth_b, valid_b = _dust3r_input(vb, 1, size, square_ok, alpha_min)
    out = inference([(ia, ib), (ib, ia)], net, device, batch_size=1, verbose=False)
    p1, p2 = out["pred1"], out["pred2"]
    conf1 = [_item(p1["conf"], k) for k in (0, 1)]
    conf2 = [_item(p2["conf"], k) for k in (0, 1)]
    # direction 0: A is the reference frame (pair (A, B)); direction 1: B is (pair (B, A))
    k = 0 if conf1[0].mean() * conf2[0].mean() >= conf1[1].mean() * conf2[1].mean() else 1
    X_ref, X_other = _item(p1["pts3d"], k), _item(p2["pts3d_in_other_view"], k)
    C_ref, C_other = conf1[k], conf2[k]
    if k == 0:  # ref = A; PnP gives cam B from A's camera frame
        cam_other, valid_other = cam_b, valid_b
    else:
        cam_other, valid_other = cam_a, valid_a
    pose = _pnp(X_other, cam_other, (C_other > min_conf) & valid_other, reproj=pnp_reproj,
                iterations=pnp_iterations)
    if pose is None:
        return _failure("dust3r", "PnP on the DUSt3R point map failed", [(i, j)])
    R, t, n_pnp = pose  # x_other = R x_ref + t  (dust3r units)
    Xo_in_other = X_other @ R.T + t
    if k == 0:
        Dbar_a, Dbar_b, C_a, C_b = X_ref[..., 2], Xo_in_other[..., 2], C_ref, C_other
        R_rel, t_rel = R.T, -R.T @ t  # cam B -> cam A
        X_b_in_a = X_other  # B's pixels' points in cam A (dust3r units)
    else:
        Dbar_a, Dbar_b, C_a, C_b = Xo_in_other[..., 2], X_ref[..., 2], C_other, C_ref
        R_rel, t_rel = R, t  # cam B (ref) -> cam A
        X_b_in_a = X_ref @ R.T + t
    ok_a = valid_a & (C_a > min_conf) & (Dbar_a > 0)
    ok_b = valid_b & (C_b > min_conf) & (Dbar_b > 0)
    if ok_a.sum() < 10 or ok_b.sum() < 10:
        return _failure("dust3r", "too few confident pixels with rendered depth for the scale", [(i, j)])
    s = depth_ratio_scale(depth_a, Dbar_a, C_a, depth_b, Dbar_b, C_b, valid_a=ok_a, valid_b=ok_b)
    k_a = _depth_ratio_sum(depth_a, Dbar_a, C_a, ok_a, True)  # A's units per DUSt3R unit
    f64 = lambda x: torch.as_tensor(np.asarray(x, np.float64))  # noqa: E731
    T_c2_c1 = Sim3(f64(s).reshape(()), f64(R_rel), f64(k_a * t_rel))
    T = camera_sim3(va.camera).inverse() @ T_c2_c1 @ camera_sim3(vb.camera)
    # consistency report: B's rendered surface points vs DUSt3R's view of them placed in A's world
    sel = np.flatnonzero(ok_b.ravel())
    if len(sel) > max_points:
        sel = sel[np.linspace(0, len(sel) - 1, max_points).astype(np.int64)]
    Hb, Wb = ok_b.shape
    uv = np.stack([sel % Wb + 0.5, sel // Wb + 0.5], 1)
    src = cam_b.unproject(torch.from_numpy(uv), torch.from_numpy(depth_b.ravel()[sel])).numpy()
    x_a_cam = k_a * X_b_in_a.reshape(-1, 3)[sel].astype(np.float64)
    dst = ((torch.from_numpy(x_a_cam) - va.camera.t) @ va.camera.R).numpy()  # cam A -> A's world
    res = np.linalg.norm(T.apply(torch.from_numpy(src)).numpy() - dst, axis=1)
    threshold = float(threshold_frac * np.median(depth_a[ok_a]))
    inl = res < threshold
    n_in, n = int(inl.sum()), len(src)
    rmse = float(np.sqrt((res[inl] ** 2).mean())) if n_in else float("nan")
    details = {"direction": "A-ref" if k == 0 else "B-ref", "pnp_inliers": n_pnp, "scale": s, "k_a": k_a}
    result = CoarseResult(T, n, n_in, n_in / max(n, 1), rmse, [(i, j)], src, dst, inl, C_b.ravel()[sel],
                          np.zeros(n, np.int64), threshold, "dust3r", f"DUSt3R on pair {(i, j)}", details)
    if n_in / max(n, 1) < min_inlier_ratio:
        result.transform = None
        result.message = (f"DUSt3R geometry agrees with the rendered depth on only {n_in}/{n} pixels "
                          f"(below {min_inlier_ratio:.0%})")
    return result


COARSE_BACKENDS: dict[str, Callable[..., CoarseResult]] = {"keypoints": _coarse_keypoints,
                                                           "dust3r": _coarse_dust3r}


def estimate_coarse(views_a: Sequence[View], views_b: Sequence[View], pairs, backend: str = "keypoints",
                    **opts) -> CoarseResult:
    """Coarse B -> A Sim(3) from ranked view pairs (PairScore from rank_pairs, or (i, j) tuples).

    opts go to the backend (see _coarse_keypoints and _coarse_dust3r).
    """
    try:
        fn = COARSE_BACKENDS[backend]
    except KeyError:
        raise ValueError(f"unknown coarse backend {backend!r} (choose from {', '.join(sorted(COARSE_BACKENDS))})") from None
    return fn(list(views_a), list(views_b), pairs, **opts)
