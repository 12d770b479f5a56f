"""The built-in demonstration: two partial models of a procedural room, a random Sim(3), registration
with the same code path as `photoreg register`, and errors against the known truth."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ..geometry.sim3 import Sim3
from ..model import GaussianModel
from ..fusion.fuse import fuse, fusion_mode, fusion_summary
from ..rendering import render
from .scene import make_partial_model, make_room, make_trajectories, random_sim3


def make_demo_pair(overlap: float = 0.5, seed: int = 0, n_gaussians: int = 40_000, width: int = 256,
                   recolour=None):
    """Everything the demo needs, deterministic in `seed`.

    recolour: optional f(scene, meta) -> scene applied to the room before the partial models are cut
    from it (benchmarks/wild.py's untextured room).
    Returns a dict: scene, meta, model_a, model_b (in its own random frame), cams_a, cams_b (B's, in
    B's frame), cams_test (A's frame), truth (the Sim3 mapping B into A's frame)."""
    scene, meta = make_room(seed=seed, n_gaussians=n_gaussians)
    if recolour is not None:
        scene = recolour(scene, meta)
    h = round(width * 3 / 4)
    cams_a, cams_b, cams_test = make_trajectories(meta, overlap, seed=seed, width=width, height=h, model=scene)
    model_a = make_partial_model(scene, cams_a, seed=2 * seed + 1)
    model_b_world = make_partial_model(scene, cams_b, seed=2 * seed + 2)
    s, R, t = random_sim3(seed, extent=float(meta["extent"]))
    G = Sim3(torch.tensor(s, dtype=torch.float64), R, t)  # scene frame -> B's own frame
    return {
        "scene": scene, "meta": meta, "model_a": model_a, "model_b": G.apply_to_model(model_b_world),
        "cams_a": cams_a, "cams_b": [G.apply_to_camera(c) for c in cams_b], "cams_test": cams_test,
        "truth": G.inverse(),
    }


def heldout_psnr(model: GaussianModel, scene: GaussianModel, cameras, backend="auto") -> float:
    """Mean PSNR of `model` against the ground-truth scene over held-out cameras."""
    from ..eval.metrics import psnr

    vals = []
    with torch.no_grad():
        for cam in cameras:
            vals.append(psnr(render(model, cam, backend=backend).rgb, render(scene, cam, backend=backend).rgb))
    return sum(vals) / len(vals)


def run_demo(overlap: float = 0.5, seed: int = 0, config=None, n_gaussians: int = 40_000,
             evaluate_psnr: bool = True) -> dict:
    """Generate, register, evaluate. Returns a dict with the data, the result and the errors."""
    from ..eval.metrics import transform_errors
    from ..registration.pipeline import register

    t0 = time.perf_counter()
    d = make_demo_pair(overlap, seed, n_gaussians)
    t_gen = time.perf_counter() - t0
    result = register(d["model_a"], d["model_b"], d["cams_a"], d["cams_b"], config=config)
    extent = float(d["meta"]["extent"])
    errors = {}
    if result.transform is not None:
        errors["final"] = transform_errors(result.transform, d["truth"], d["model_b"].means, extent)
        coarse = result.stages["coarse"]["transform"]
        if coarse is not None:
            errors["coarse"] = transform_errors(Sim3.from_matrix(coarse["matrix"]), d["truth"], d["model_b"].means, extent)
    cameras = (d["cams_a"], d["cams_b"])
    mode = fusion_mode("auto", cameras, (len(d["model_a"]), len(d["model_b"])))
    fused = result.fuse(d["model_a"], d["model_b"], mode, cameras) if result.transform is not None else None
    if evaluate_psnr and fused is not None:
        pair, truth = [d["model_a"], d["model_b"]], [Sim3.identity(), d["truth"]]
        truth_fused = fuse(pair, truth, mode=mode, cameras=list(cameras))
        errors["psnr_fused"] = heldout_psnr(fused, d["scene"], d["cams_test"])
        errors["psnr_fused_with_true_transform"] = heldout_psnr(truth_fused, d["scene"], d["cams_test"])
        errors["psnr_concat"] = heldout_psnr(fuse(pair, [Sim3.identity(), result.transform]), d["scene"], d["cams_test"])
        errors["psnr_concat_with_true_transform"] = heldout_psnr(fuse(pair, truth), d["scene"], d["cams_test"])
    return {"data": d, "result": result, "errors": errors, "fused": fused, "fusion_mode": mode, "generation_s": t_gen,
            "truth": d["truth"]}


def write_demo_outputs(out: dict, outdir: Path, overlap: float, seed: int) -> dict:
    """model_a.ply, model_b.ply, cameras_*.json, fused.ply (when registered), registration.json."""
    from ..io import save_model, write_cameras_json
    from ..io.registration_file import registration_json, write_json

    d, result = out["data"], out["result"]
    outdir.mkdir(parents=True, exist_ok=True)
    save_model(d["model_a"], outdir / "model_a.ply")
    save_model(d["model_b"], outdir / "model_b.ply")
    write_cameras_json(d["cams_a"], outdir / "cameras_a.json")
    write_cameras_json(d["cams_b"], outdir / "cameras_b.json")
    doc = registration_json(["model_a.ply", "model_b.ply"], result, force=True)  # the demo shows its estimate
    if out["fused"] is not None:
        save_model(out["fused"], outdir / "fused.ply")
        doc["fusion"] = fusion_summary(out["fusion_mode"], [d["model_a"], d["model_b"]], out["fused"])
    doc["demo"] = {"overlap": overlap, "seed": seed, "truth": out["truth"].to_dict(), "errors": out["errors"],
                   "generation_s": out["generation_s"], "extent": float(d["meta"]["extent"])}
    write_json(outdir / "registration.json", doc)
    return doc


def make_negative_pair(kind: str = "unrelated", seed: int = 0, n_gaussians: int = 40_000, width: int = 256):
    """A pair that must NOT register: models of two different rooms ("unrelated"), or of two parts
    of one room that share (almost) nothing ("disjoint"). B gets a random Sim(3) as in the demo."""
    scene, meta = make_room(seed=seed, n_gaussians=n_gaussians)
    h = round(width * 3 / 4)
    if kind == "unrelated":
        other, other_meta = make_room(seed=seed + 10_000, n_gaussians=n_gaussians)
        cams_a, _, _ = make_trajectories(meta, 0.5, seed=seed, width=width, height=h, model=scene)
        _, cams_b, _ = make_trajectories(other_meta, 0.5, seed=seed + 1, width=width, height=h, model=other)
        model_a = make_partial_model(scene, cams_a, seed=2 * seed + 1)
        model_b_world = make_partial_model(other, cams_b, seed=2 * seed + 2)
    elif kind == "disjoint":
        cams_a, cams_b, _ = make_trajectories(meta, 0.02, seed=seed, width=width, height=h, model=scene, arc_deg=60.0)
        model_a = make_partial_model(scene, cams_a, seed=2 * seed + 1)
        model_b_world = make_partial_model(scene, cams_b, seed=2 * seed + 2)
    else:
        raise ValueError(f"unknown negative pair kind {kind!r}")
    s, R, t = random_sim3(seed, extent=float(meta["extent"]))
    G = Sim3(torch.tensor(s, dtype=torch.float64), R, t)
    return {"model_a": model_a, "model_b": G.apply_to_model(model_b_world), "cams_a": cams_a,
            "cams_b": [G.apply_to_camera(c) for c in cams_b]}
