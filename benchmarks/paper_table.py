"""The paper's experiment on real captures: held-out views, baselines, ground-truth transform errors.

    python benchmarks/paper_table.py                 # everything (trains models once, cached)
    python benchmarks/paper_table.py --smoke         # tiny CI version (< 60 s): demo scene, few methods
    python benchmarks/paper_table.py --scenes demo   # only the demo rows
    python benchmarks/paper_table.py --train-only    # only train/cache the models

For each real scene (../shared/data/snowmiku_plush, ../shared/data/fox): every 5th image in
azimuth order is held out (20 %); the rest, sorted by the azimuth of the camera about the point the
cameras look at, is split into A = the first 55 % of the azimuth range and B = the last 75 %
("moderate" overlap: 30 % of the range in both) or the last 55 % ("low": 10 %). Models A, B and the
upper bound (all training images) are trained with photoreg's trainer and cached under
~/.cache/photoreg/paper_table/. B and its cameras are moved by a random Sim(3) (scale log-uniform in
[0.2, 5], photoreg.demo.random_sim3); since A and B were trained in the same frame, the truth is the
inverse of that Sim(3). Demo scene: photoreg.demo's pair at overlaps 0.1 / 0.3 / 0.6 (its partial
models are the "trained" models; the truth is known; held-out cameras are the demo's test cameras,
reference images renders of the full scene, upper bound = A and B fused with the true transform).

Every method runs in its own subprocess (wall time, CPU time and peak RSS measured there) on the
same files; each method's transform T is fused by visibility fusion (fusion/fuse.py; the default with
cameras before select became it for small pairs: results/fusion.md), by the fusion photoreg writes by default
("PSNR default": select for these pairs), and, as the paper did, by concatenating A and T(B); all three
are evaluated on the held-out images (PSNR; SSIM twice: over the valid region, photoreg's convention, and
zero-padded as INRIA's 3DGS code computes it, "SSIM INRIA"; LPIPS with --lpips-net/--lpips-lin, else n/a). "+ft": the
visibility-fused model after photoreg's fine-tune (training/finetune.py, --finetune N iterations)
on A's and B's training images, started from the method's T and refining it; "rot +ft" its rotation
error after. The upper bound and the true-transform fusion get the same N iterations. "success" = within 2 deg, 2 % of the extent, 2 %
scale of the truth; "reported" = the method's own verdict (photoreg's confidence >= 0.5), so a reported row that is
no success is a wrong success.

Writes benchmarks/results/paper_table.json and .md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import photoreg  # noqa: E402,F401  (before torch: OMP_WAIT_POLICY)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from photoreg.eval.metrics import psnr, ssim, ssim_inria, transform_errors
from photoreg.geometry.sim3 import Sim3, umeyama
from photoreg.io import load_model, read_cameras, save_model, write_cameras_json
from photoreg.fusion.fuse import fuse, fusion_mode
from photoreg.model import GaussianModel
from photoreg.rendering import render
from photoreg.training.data import TrainingData

HERE = Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data"
CACHE = Path(os.environ.get("PHOTOREG_CACHE", Path.home() / ".cache" / "photoreg")) / "paper_table"
METHODS = ["photoreg", "photoreg_no_refine", "icp_from_coarse", "icp_identity", "colmap", "splatreg"]
SUCCESS = {"rotation_deg": 2.0, "translation_frac": 0.02, "scale_rel": 0.02}
REAL = {
    # width, iterations, max Gaussians of the trained models
    "snowmiku_plush": dict(width=128, iterations=700, max_gaussians=15000),
    "fox": dict(width=112, iterations=700, max_gaussians=15000),
    # a reflective museum object in a room (COLMAP cameras); not in the default --scenes
    "mold_gold_cape": dict(width=128, iterations=700, max_gaussians=15000),
}
SPLITS = {"moderate": (0.55, 0.25), "low": (0.55, 0.45)}  # A = [0, a], B = [b, 1] of the azimuth range


# --------------------------------------------------------------------------------------------
# splits
# --------------------------------------------------------------------------------------------
def azimuths(cameras) -> np.ndarray:
    from photoreg.training.data import look_at_centre

    c = look_at_centre(cameras)
    up = -np.mean([cam.R_c2w[:, 1].numpy() for cam in cameras], axis=0)
    up /= np.linalg.norm(up)
    e1 = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    d = np.stack([cam.center.numpy() - c for cam in cameras])
    az = np.arctan2(d @ e2, d @ e1)
    # put the wrap-around in the largest gap, so that an arc is one interval
    s = np.sort(az)
    gaps = np.diff(np.concatenate([s, s[:1] + 2 * np.pi]))
    start = s[(np.argmax(gaps) + 1) % len(s)]
    return np.mod(az - start, 2 * np.pi)


def make_splits(cameras) -> dict:
    az = azimuths(cameras)
    order = np.argsort(az, kind="stable")
    test = sorted(order[2::5].tolist())
    train = [i for i in order.tolist() if i not in set(test)]
    lo, hi = az[train].min(), az[train].max()
    f = (az - lo) / max(hi - lo, 1e-9)
    out = {"test": test, "all": sorted(train)}
    a_end = SPLITS["moderate"][0]
    out["A"] = sorted(i for i in train if f[i] <= a_end)
    for level, (_, b_start) in SPLITS.items():
        out[f"B_{level}"] = sorted(i for i in train if f[i] >= b_start)
    out["azimuth_range_deg"] = float(np.degrees(hi - lo))
    return out


# --------------------------------------------------------------------------------------------
# models (trained once, cached)
# --------------------------------------------------------------------------------------------
_DATA_CACHE: dict = {}


def scene_data(scene: str, width: int):
    from photoreg.training import load_training_data

    key = (scene, width)
    if key not in _DATA_CACHE:
        _DATA_CACHE[key] = load_training_data(data=DATA / scene, width=width)
    return _DATA_CACHE[key]


def trained_model(scene: str, part: str, indices, params: dict, log=print) -> tuple[GaussianModel, dict]:
    from photoreg.training import TrainConfig, train_model

    h = hashlib.sha1(json.dumps([scene, part, list(map(int, indices)), params], sort_keys=True).encode()).hexdigest()[:10]
    path = CACHE / f"{scene}_{part}_{h}.ply"
    meta_path = path.with_suffix(".json")
    if path.is_file() and meta_path.is_file():
        return load_model(path), json.loads(meta_path.read_text())
    data = scene_data(scene, params["width"]).subset(indices)
    log(f"[train] {scene} {part}: {len(data)} images, {params}")
    cfg = TrainConfig(iterations=params["iterations"], max_gaussians=params["max_gaussians"], seed=0)
    res = train_model(data, cfg)
    CACHE.mkdir(parents=True, exist_ok=True)
    save_model(res.model, path)
    meta = {"images": len(data), "gaussians": len(res.model), "seconds": res.seconds, "cpu_seconds": res.cpu_seconds,
            "init": res.config["init"], **params, "final_loss": res.losses[-1][1]}
    meta_path.write_text(json.dumps(meta, indent=1))
    log(f"[train] {scene} {part}: {meta}")
    return res.model, meta


# --------------------------------------------------------------------------------------------
# methods (each in a subprocess: python paper_table.py --method NAME --run-dir DIR)
# --------------------------------------------------------------------------------------------
def _peak_rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return math.nan


def _icp(a: GaussianModel, b: GaussianModel, init: np.ndarray) -> tuple[np.ndarray, dict]:
    import open3d as o3d

    def cloud(m):
        keep = torch.sigmoid(m.opacity_logits) > 0.3
        p = m.means[keep].double().numpy()
        if len(p) > 20000:
            p = p[np.random.default_rng(0).choice(len(p), 20000, replace=False)]
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(p)
        return pc

    src, dst = cloud(b), cloud(a)
    ext = np.linalg.norm(np.asarray(dst.get_max_bound()) - np.asarray(dst.get_min_bound()))
    est = o3d.pipelines.registration.TransformationEstimationPointToPoint(with_scaling=True)
    crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100)
    T = np.asarray(init, dtype=np.float64)
    for frac in (0.05, 0.02, 0.01):  # coarse-to-fine correspondence distance (fraction of A's extent)
        r = o3d.pipelines.registration.registration_icp(src, dst, frac * ext, T, est, crit)
        T = np.asarray(r.transformation)
    return T, {"fitness": float(r.fitness), "inlier_rmse": float(r.inlier_rmse)}


def _colmap(a, b, cams_a, cams_b, work: Path) -> tuple[np.ndarray | None, dict]:
    """SfM (pycolmap) on renders of both models at their own cameras, then the Sim(3) between the
    reconstructed camera centres and each model's known camera centres."""
    import pycolmap
    from PIL import Image

    img_dir = work / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    names = {}
    for tag, m, cams in (("a", a, cams_a), ("b", b, cams_b)):
        for i, cam in enumerate(cams):
            c = cam.resized(min(cam.width, 256)) if cam.width > 256 else cam
            with torch.no_grad():
                rgb = render(m, c, backend="numba").rgb
            name = f"{tag}_{i:03d}.png"
            Image.fromarray((rgb.clamp(0, 1).numpy() * 255).round().astype(np.uint8)).save(img_dir / name)
            names[name] = (tag, cam)
    db = work / "database.db"
    opts = pycolmap.FeatureExtractionOptions() if hasattr(pycolmap, "FeatureExtractionOptions") else None
    kw = {"camera_mode": pycolmap.CameraMode.PER_IMAGE, "device": pycolmap.Device.cpu}
    if opts is not None:
        kw["extraction_options"] = opts
    pycolmap.extract_features(db, img_dir, **kw)
    pycolmap.match_exhaustive(db)
    recs = pycolmap.incremental_mapping(db, img_dir, work / "sparse")
    if not recs:
        return None, {"reason": "no reconstruction"}
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    ca, ra, cb, rb = [], [], [], []
    for img in rec.images.values():
        hp = getattr(img, "has_pose", True)
        if not (hp() if callable(hp) else hp):
            continue
        tag, cam = names[img.name]
        centre = img.projection_center() if hasattr(img, "projection_center") else img.cam_from_world().inverse().translation
        (ca if tag == "a" else cb).append(cam.center.numpy())
        (ra if tag == "a" else rb).append(np.asarray(centre))
    info = {"registered_a": len(ca), "registered_b": len(cb), "images": len(names)}
    if len(ca) < 3 or len(cb) < 3:
        info["reason"] = f"too few registered images of A ({len(ca)}) or B ({len(cb)}) in one reconstruction"
        return None, info
    t = lambda x: torch.tensor(np.array(x), dtype=torch.float64)  # noqa: E731
    rec_to_a = umeyama(t(ra), t(ca))
    rec_to_b = umeyama(t(rb), t(cb))
    return (rec_to_a @ rec_to_b.inverse()).matrix().numpy(), info


def _splatreg(a: GaussianModel, b: GaussianModel) -> tuple[np.ndarray, dict]:
    import splatreg

    def g(m):
        return splatreg.Gaussians(means=m.means.float(), quats=m.quats.float(), scales=m.log_scales.float(),
                                  opacities=torch.sigmoid(m.opacity_logits).float(), colors=m.sh[:, :1].float(),
                                  log_scales=True)

    r = splatreg.register(g(a), g(b), init="robust", transform="sim3")
    info = {"converged": bool(r.converged), "scale": float(r.scale)}
    for k in ("confidence", "ambiguous"):
        if k in (r.info or {}):
            v = r.info[k]
            info[k] = v if isinstance(v, (bool, int, float, str)) else str(v)
    return np.asarray(r.T.detach().double().cpu().numpy() if torch.is_tensor(r.T) else r.T, dtype=np.float64), info


def run_method(name: str, run_dir: Path) -> dict:
    """Runs in a subprocess. Returns {"matrix": 4x4 or None, "claimed_success", "info", timings, memory}."""
    from photoreg.registration.pipeline import RegistrationConfig, register

    a, b = load_model(run_dir / "a.ply"), load_model(run_dir / "b.ply")
    cams_a, cams_b = read_cameras(run_dir / "cams_a.json"), read_cameras(run_dir / "cams_b.json")
    t0, c0 = time.perf_counter(), time.process_time()
    out = {"method": name, "matrix": None, "claimed_success": False, "info": {}}
    try:
        if name in ("photoreg", "photoreg_no_refine"):
            r = register(a, b, cams_a, cams_b, config=RegistrationConfig(refine=(name == "photoreg")))
            out["matrix"] = r.transform.matrix().tolist() if r.transform is not None else None
            out["claimed_success"] = bool(r.success)
            out["info"] = {"confidence": r.confidence, "reason": r.reason}
            coarse = (r.stages.get("coarse") or {}).get("transform")
            if coarse is not None:
                (run_dir / "coarse.json").write_text(json.dumps({"matrix": coarse["matrix"]}))
        elif name in ("icp_from_coarse", "icp_identity"):
            if name == "icp_from_coarse":
                cj = run_dir / "coarse.json"
                if not cj.is_file():
                    raise RuntimeError("photoreg gave no coarse estimate to start from")
                init = np.array(json.loads(cj.read_text())["matrix"], dtype=np.float64)
            else:
                init = np.eye(4)
            T, info = _icp(a, b, init)
            out["matrix"], out["info"], out["claimed_success"] = T.tolist(), info, info["fitness"] > 0.3
        elif name == "colmap":
            with tempfile.TemporaryDirectory(dir=run_dir) as tmp:
                T, info = _colmap(a, b, cams_a, cams_b, Path(tmp))
            out["matrix"] = T.tolist() if T is not None else None
            out["info"], out["claimed_success"] = info, T is not None
        elif name == "splatreg":
            T, info = _splatreg(a, b)
            out["matrix"], out["info"] = T.tolist(), info
            out["claimed_success"] = not bool(info.get("ambiguous", False))
        else:
            raise ValueError(name)
    except ImportError as e:
        out["status"] = f"not available here: {e}"
    except Exception as e:  # a method that fails is reported as failed
        out["status"] = f"failed: {type(e).__name__}: {str(e)[:200]}"
    out["wall_s"] = time.perf_counter() - t0
    out["cpu_s"] = time.process_time() - c0
    out["peak_rss_mb"] = _peak_rss_mb()
    return out


def call_method(name: str, run_dir: Path, timeout: float) -> dict:
    res_path = run_dir / f"result_{name}.json"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--method", name, "--run-dir", str(run_dir)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"method": name, "matrix": None, "status": f"failed: timed out after {timeout:.0f} s",
                "wall_s": time.perf_counter() - t0}
    if p.returncode != 0 or not res_path.is_file():
        tail = (p.stderr or "").strip().splitlines()[-1:] or ["?"]
        return {"method": name, "matrix": None, "status": f"failed: exit {p.returncode}: {tail[0][:200]}",
                "wall_s": time.perf_counter() - t0}
    return json.loads(res_path.read_text())


# --------------------------------------------------------------------------------------------
# evaluation
# --------------------------------------------------------------------------------------------
LPIPS_METRIC = None  # photoreg.eval.lpips.LPIPS when --lpips-net and --lpips-lin are given


@torch.no_grad()
def image_metrics(model: GaussianModel, cameras, images) -> dict:
    ps, ss, si, lp = [], [], [], []
    for cam, img in zip(cameras, images):
        out = render(model, cam, backend="numba").rgb
        ps.append(psnr(out, img))
        ss.append(ssim(out, img))  # valid region (photoreg's convention)
        si.append(ssim_inria(out, img))  # zero-padded, as INRIA's 3DGS code and the paper's tables
        if LPIPS_METRIC is not None:
            lp.append(LPIPS_METRIC(out.clamp(0, 1), img))
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "ssim_inria": float(np.mean(si)),
            **({"lpips": float(np.mean(lp))} if lp else {})}


def fused_metrics(a, b, T: Sim3, cams_a, cams_b, test_cams, test_imgs) -> dict:
    """Held-out metrics of A and T(B) merged by visibility fusion (the table's PSNR column, as in every
    earlier run), by the fusion photoreg writes by default for this pair (fuse.fusion_mode("auto"):
    select for a pair of at most 100k Gaussians with cameras; "psnr_default"), and stacked
    (concatenation, the paper's fusion)."""
    pair, transforms, cams = [a, b], [Sim3.identity(), T], [cams_a, cams_b]
    vis = image_metrics(fuse(pair, transforms, mode="visibility", cameras=cams), test_cams, test_imgs)
    cat = image_metrics(fuse(pair, transforms, mode="concat"), test_cams, test_imgs)
    mode = fusion_mode("auto", cams, [len(a), len(b)])
    default = vis if mode == "visibility" else image_metrics(fuse(pair, transforms, mode=mode, cameras=cams),
                                                             test_cams, test_imgs)
    return {**vis, "psnr_concat": cat["psnr"], "ssim_concat": cat["ssim"], "psnr_default": default["psnr"],
            "fusion_default": mode}


def finetuned_metrics(models, transforms, datasets, iterations, test_cams, test_imgs, truth=None, extent=None) -> dict:
    """Held-out metrics after photoreg's fine-tune (training/finetune.py) of the models and
    transforms on every dataset's images; with `truth`, the errors of the fine-tuned transform."""
    from photoreg.training.finetune import FinetuneConfig, finetune

    res = finetune(models, transforms, datasets, config=FinetuneConfig(iterations=iterations))
    m = image_metrics(res.model, test_cams, test_imgs)
    out = {"psnr_ft": m["psnr"], "ssim_ft": m["ssim"], "ssim_inria_ft": m["ssim_inria"], "ft_s": res.seconds,
           **({"lpips_ft": m["lpips"]} if "lpips" in m else {})}
    if truth is not None:
        err = transform_errors(res.transforms[-1], truth, models[-1].means, extent)
        out.update({f"{k}_ft": v for k, v in err.items()})
        out["success_ft"] = all(err[k] < v for k, v in SUCCESS.items())
    return out


def reference_fusion(a, b, truth, cams_a, cams_b, test_cams, test_imgs, datasets, args, extent) -> dict:
    """A and B fused with the true transform (and fine-tuned, when the table has that column)."""
    out = fused_metrics(a, b, truth, cams_a, cams_b, test_cams, test_imgs)
    if args.finetune:
        out.update(finetuned_metrics([a, b], [Sim3.identity(), truth], datasets, args.finetune, test_cams, test_imgs,
                                     truth, extent))
    return out


def previous_rows(args, scene, overlap) -> dict | None:
    """{method: row} of this scene and overlap in the --reuse-transforms file (None: run every method)."""
    if args.reused_rows is None:
        return None
    return {r["method"]: r for r in args.reused_rows if r["scene"] == scene and str(r["overlap"]) == str(overlap)}


def evaluate_row(row_id, a, b, truth: Sim3, cams_a, cams_b, test_cams, test_imgs, extent, methods, run_dir, args,
                 log, datasets=None, previous=None) -> list:
    """One row per method. datasets: (A's, B's) TrainingData for the fine-tune columns (B's cameras
    in B's moved frame); previous: {method: row} of an earlier run whose transforms are reused."""
    run_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in methods:
        if previous and name in previous:
            res = {**previous[name], "info": {**previous[name].get("info", {}), "reused_from_earlier_run": True}}
        else:
            res = call_method(name, run_dir, args.timeout)
        row = {**row_id, "method": name, "status": res.get("status", "ok"), "claimed_success": res.get("claimed_success"),
               "wall_s": res.get("wall_s"), "cpu_s": res.get("cpu_s"), "peak_rss_mb": res.get("peak_rss_mb"),
               "info": res.get("info", {})}
        if res.get("matrix") is not None:
            try:
                T = Sim3.from_matrix(torch.tensor(res["matrix"], dtype=torch.float64), tol=1e-2)
            except Exception as e:
                T = None
                row["status"] = f"failed: not a similarity transform ({e})"
            if T is not None:
                err = transform_errors(T, truth, b.means, extent)
                row.update(err)
                row["success"] = row["status"] == "ok" and all(err[k] < v for k, v in SUCCESS.items())
                row["matrix"] = T.matrix().tolist()
                row.update(fused_metrics(a, b, T, cams_a, cams_b, test_cams, test_imgs))
                if args.finetune and datasets is not None:
                    row.update(finetuned_metrics([a, b], [Sim3.identity(), T], datasets, args.finetune, test_cams,
                                                 test_imgs, truth, extent))
        else:
            row["success"] = False
            if row["status"] == "ok":
                row["status"] = "failed: no transform"
        row.setdefault("lpips", "n/a")
        log(f"  {row_id} {name:20s} {row['status'][:60]:60s} success={row.get('success')} "
            f"rot={row.get('rotation_deg', float('nan')):.3f} psnr={row.get('psnr', float('nan')):.2f} "
            f"ft={row.get('psnr_ft', float('nan')):.2f} rot_ft={row.get('rotation_deg_ft', float('nan')):.3f} "
            f"wall={row.get('wall_s') or 0:.1f}s")
        rows.append(row)
    return rows


def write_run_inputs(run_dir: Path, a, b, cams_a, cams_b):
    run_dir.mkdir(parents=True, exist_ok=True)
    for f in run_dir.glob("*.json"):
        f.unlink()
    save_model(a, run_dir / "a.ply")
    save_model(b, run_dir / "b.ply")
    write_cameras_json(cams_a, run_dir / "cams_a.json")
    write_cameras_json(cams_b, run_dir / "cams_b.json")


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------
def real_scene_rows(scene: str, methods, args, log) -> tuple[list, dict]:
    from photoreg.demo.scene import random_sim3

    params = dict(REAL[scene])
    if args.iterations:
        params["iterations"] = args.iterations
    data = scene_data(scene, params["width"])
    sp = make_splits(data.cameras)
    test_cams = [data.cameras[i] for i in sp["test"]]
    test_imgs = [data.images[i] for i in sp["test"]]
    info = {"images": len(data), "held_out": len(sp["test"]), "A": len(sp["A"]),
            "B_moderate": len(sp["B_moderate"]), "B_low": len(sp["B_low"]),
            "azimuth_range_deg": sp["azimuth_range_deg"], "training": params,
            "resolution": f"{data.cameras[0].width}x{data.cameras[0].height}", "notes": data.notes}
    upper, meta_u = trained_model(scene, "all", sp["all"], params, log)
    model_a, meta_a = trained_model(scene, "A", sp["A"], params, log)
    info["models"] = {"all": meta_u, "A": meta_a}
    info["upper_bound"] = image_metrics(upper, test_cams, test_imgs)
    info["A_alone"] = image_metrics(model_a, test_cams, test_imgs)
    if args.finetune and not args.train_only:  # the same extra iterations for the upper bound: a fair reference
        info["upper_bound_finetuned"] = finetuned_metrics([upper], [None], [data.subset(sp["all"])], args.finetune,
                                                          test_cams, test_imgs)
    log(f"[{scene}] upper bound {info['upper_bound']}, A alone {info['A_alone']}")
    if args.train_only:
        for level in SPLITS:
            trained_model(scene, f"B_{level}", sp[f"B_{level}"], params, log)
        return [], info
    extent = float((model_a.means.max(0).values - model_a.means.min(0).values).norm())
    pts = torch.stack([c.center for c in data.cameras])
    cam_extent = float((pts.max(0).values - pts.min(0).values).norm())
    rows = []
    for k, level in enumerate(SPLITS):
        model_b, meta_b = trained_model(scene, f"B_{level}", sp[f"B_{level}"], params, log)
        info["models"][f"B_{level}"] = meta_b
        s, R, t = random_sim3(1000 + k, extent=cam_extent)
        G = Sim3(torch.tensor(s, dtype=torch.float64), R, t)
        b_moved = G.apply_to_model(model_b)
        cams_b = [G.apply_to_camera(data.cameras[i]) for i in sp[f"B_{level}"]]
        cams_a = [data.cameras[i] for i in sp["A"]]
        truth = G.inverse()
        datasets = (data.subset(sp["A"]), TrainingData(cams_b, [data.images[i] for i in sp[f"B_{level}"]]))
        info[f"true_transform_fusion_{level}"] = reference_fusion(model_a, b_moved, truth, cams_a, cams_b, test_cams,
                                                                  test_imgs, datasets, args, cam_extent)
        run_dir = CACHE / "runs" / f"{scene}_{level}"
        write_run_inputs(run_dir, model_a, b_moved, cams_a, cams_b)
        row_id = {"scene": scene, "overlap": level, "random_scale": s}
        rows += evaluate_row(row_id, model_a, b_moved, truth, cams_a, cams_b, test_cams, test_imgs, cam_extent, methods,
                             run_dir, args, log, datasets, previous_rows(args, scene, level))
    return rows, info


def demo_rows(overlaps, methods, args, log, n_gaussians=40000, width=256) -> tuple[list, dict]:
    from photoreg.demo.run import make_demo_pair

    rows, info = [], {}
    for ov in overlaps:
        d = make_demo_pair(ov, seed=0, n_gaussians=n_gaussians, width=width)
        test_cams = d["cams_test"]
        with torch.no_grad():
            test_imgs = [render(d["scene"], c, backend="numba").rgb for c in test_cams]
        extent = float(d["meta"]["extent"])
        # the demo's "images": renders of the full scene at each model's cameras (B's moved into A's frame)
        with torch.no_grad():
            imgs = [[render(d["scene"], c, backend="numba").rgb for c in cams]
                    for cams in (d["cams_a"], [d["truth"].apply_to_camera(c) for c in d["cams_b"]])]
        datasets = (TrainingData(d["cams_a"], imgs[0]), TrainingData(d["cams_b"], imgs[1]))
        true_fused = reference_fusion(d["model_a"], d["model_b"], d["truth"], d["cams_a"], d["cams_b"], test_cams,
                                      test_imgs, datasets, args, extent)
        info[f"overlap_{ov}"] = {"upper_bound_true_transform_fusion": true_fused,
                                 "A_alone": image_metrics(d["model_a"], test_cams, test_imgs),
                                 "gaussians": [len(d["model_a"]), len(d["model_b"])]}
        run_dir = CACHE / "runs" / f"demo_{ov}_{n_gaussians}_{width}"
        write_run_inputs(run_dir, d["model_a"], d["model_b"], d["cams_a"], d["cams_b"])
        row_id = {"scene": "demo", "overlap": ov}
        rows += evaluate_row(row_id, d["model_a"], d["model_b"], d["truth"], d["cams_a"], d["cams_b"], test_cams,
                             test_imgs, extent, methods, run_dir, args, log, datasets, previous_rows(args, "demo", ov))
    return rows, info


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _f(x, fmt):
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, fmt)


def markdown(rows, infos, machine) -> str:
    lines = ["SSIM: valid-region mean (photoreg's convention); SSIM INRIA: zero-padded, as INRIA's 3DGS code "
             "(photoreg/eval/metrics.py ssim).", "",
             "PSNR: visibility fusion; PSNR default: the fusion photoreg writes by default (fuse.fusion_mode). "
             "success: within the limits of the truth; reported: the method's own verdict (a reported success "
             "that is not a success is a wrong one).", "",
             "| scene | overlap | method | PSNR | SSIM | SSIM INRIA | LPIPS | PSNR concat | PSNR default | PSNR +ft | SSIM +ft | rot +ft (deg) | success +ft | rot (deg) | trans (% ext) | scale (%) | "
             "success | reported | wall (s) | CPU (s) | peak RSS (MB) | status |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['overlap']} | {r['method']} | {_f(r.get('psnr'), '.2f')} | {_f(r.get('ssim'), '.3f')} | "
            f"{_f(r.get('ssim_inria'), '.3f')} | "
            f"{_f(r['lpips'], '.3f') if isinstance(r.get('lpips'), float) else r.get('lpips', 'n/a')} | "
            f"{_f(r.get('psnr_concat'), '.2f')} | {_f(r.get('psnr_default'), '.2f')} | {_f(r.get('psnr_ft'), '.2f')} | "
            f"{_f(r.get('ssim_ft'), '.3f')} | {_f(r.get('rotation_deg_ft'), '.3f')} | "
            f"{'–' if 'success_ft' not in r else 'yes' if r['success_ft'] else 'no'} | {_f(r.get('rotation_deg'), '.3f')} | "
            f"{_f(None if r.get('translation_frac') is None else 100 * r['translation_frac'], '.3f')} | "
            f"{_f(None if r.get('scale_rel') is None else 100 * r['scale_rel'], '.3f')} | "
            f"{'yes' if r.get('success') else 'no'} | "
            f"{'–' if r.get('claimed_success') is None else 'yes' if r['claimed_success'] else 'no'} | "
            f"{_f(r.get('wall_s'), '.1f')} | {_f(r.get('cpu_s'), '.1f')} | "
            f"{_f(r.get('peak_rss_mb'), '.0f')} | {r['status'][:90]} |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny CI run: demo scene at overlap 0.3, small models")
    ap.add_argument("--scenes", default="snowmiku_plush,fox,demo")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--iterations", type=int, help="override the training iterations")
    ap.add_argument("--train-only", action="store_true")
    ap.add_argument("--finetune", type=int, default=500, metavar="N",
                    help="also fine-tune each fused model N iterations on A's and B's training images (0: off)")
    ap.add_argument("--reuse-transforms", metavar="JSON",
                    help="take each method's transform, timings and memory from this earlier result file instead of "
                         "running the methods again (only the evaluation is redone)")
    ap.add_argument("--lpips-net", metavar="PTH", help="torchvision alexnet weights (alexnet-owt-7be5be79.pth), "
                                                       "with --lpips-lin: adds LPIPS (otherwise the column says n/a)")
    ap.add_argument("--lpips-lin", metavar="PTH", help="the lpips package's alex.pth (version 0.1)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per method and row")
    ap.add_argument("--out", default=str(HERE / "results" / "paper_table"))
    ap.add_argument("--method", help=argparse.SUPPRESS)
    ap.add_argument("--run-dir", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.method:  # subprocess entry
        res = run_method(args.method, Path(args.run_dir))
        Path(args.run_dir, f"result_{args.method}.json").write_text(json.dumps(res))
        return 0
    if bool(args.lpips_net) != bool(args.lpips_lin):
        ap.error("--lpips-net and --lpips-lin go together")
    if args.lpips_net:
        from photoreg.errors import InputError
        from photoreg.eval.lpips import LPIPS

        global LPIPS_METRIC
        try:
            LPIPS_METRIC = LPIPS.from_files(args.lpips_net, args.lpips_lin)
        except InputError as e:
            ap.error(str(e))
    # read before anything is written: --out may be the same file, rewritten as rows come
    args.reused_rows = json.loads(Path(args.reuse_transforms).read_text())["rows"] if args.reuse_transforms else None
    methods = args.methods.split(",")
    log_lines = []

    def log(msg):
        print(msg, flush=True)
        log_lines.append(msg)

    machine = {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
               "cpus": os.cpu_count(), "load_avg_at_start": os.getloadavg()}
    rows, infos = [], {}
    t0 = time.perf_counter()
    if args.smoke:
        args.finetune = min(args.finetune, 20)
        methods = [m for m in methods if m in ("photoreg_no_refine", "icp_from_coarse", "icp_identity")]
        r, i = demo_rows([0.3], methods, args, log, n_gaussians=6000, width=128)
        rows += r
        infos["demo"] = i
    else:
        for scene in args.scenes.split(","):
            if scene == "demo":
                if args.train_only:
                    continue
                r, i = demo_rows([0.1, 0.3, 0.6], methods, args, log)
            else:
                if not (DATA / scene).is_dir():
                    log(f"[{scene}] not found at {DATA / scene}: skipped")
                    continue
                r, i = real_scene_rows(scene, methods, args, log)
            rows += r
            infos[scene] = i
            _write(args, rows, infos, machine, time.perf_counter() - t0)  # partial results as they come
    _write(args, rows, infos, machine, time.perf_counter() - t0)
    return 0


def _write(args, rows, infos, machine, seconds):
    from photoreg.io.safe import atomic_write_text

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine, "seconds": seconds, "smoke": args.smoke, "rows": rows, "scenes": infos,
               "success_thresholds": SUCCESS, "splits": SPLITS, "training": REAL}
    atomic_write_text(out.with_suffix(".json"), json.dumps(payload, indent=1, default=str))
    atomic_write_text(out.with_suffix(".md"), markdown(rows, infos, machine) + "\n")


if __name__ == "__main__":
    sys.exit(main())
