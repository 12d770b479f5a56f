"""Render benchmark: the numba CPU backend against the torch tile-binned baseline.

    python benchmarks/render.py                          # 10k/50k/200k Gaussians x 128/256/512 px
    python benchmarks/render.py --quick                  # fewer repeats
    python benchmarks/render.py --counts 10k --sizes 128,256 --out /tmp/render.md

For every cell (Gaussian count x square image size) and backend, two fresh processes (one for the
full render() path, one for compositing alone; forked from this one before torch or numba did any
work) build the same seeded scene, measure the peak memory of their first forward+backward pass, then
time repeated forward and forward+backward passes (median). Both backends of a cell run back to back.
Prints the tables and writes benchmarks/results/render.md (`--out` elsewhere).

Peak memory: the rise of the process's resident set (RSS) during its first forward+backward pass over
its value just before it (after imports, warm-up, the scene, gc and malloc_trim). The kernel's
peak-RSS counter (VmHWM) is reset before the pass by writing 5 to /proc/self/clear_refs, so torch's
and numba's allocations are all seen (tracemalloc would see neither); later passes give a "warm"
reading over the same baseline. Where clear_refs is not writable, the growth of ru_maxrss (the
process-lifetime peak) is used for the first pass instead.
"""

from __future__ import annotations

import argparse
import ctypes
import datetime
import gc
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "render.md"
BACKENDS = ("numba", "torch")
MODES = ("render_fwd", "render_fb", "comp_fwd", "comp_fb")
GROUPS = ("render", "comp")  # one subprocess each
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
FOV_DEG = 60.0
REF_SIZE = 256  # footprint sizes are specified at this image size
BIG_FRACTION = 0.03


# ------------------------------------------------------------------------------------------
# the scene (deterministic: the same model for both backends and every image size)
# ------------------------------------------------------------------------------------------

def make_scene(n: int, seed: int = 0):
    """n random Gaussians in front of a camera at the origin looking along +z, with footprints
    like a trained 3DGS model's: at 256 px most have a standard deviation of 0.3-2 px (radius
    2-6 px after the 0.3 px^2 low-pass), 3% are large (median 5 px, up to 30 px), anisotropic, randomly
    rotated; opacities uniform in (0.01, 0.99); SH degree 3. Centres cover the view and a 10%
    margin around it (some footprints are partly off-screen, a few culled), depths 2 to 8."""
    import torch

    from photoreg.model import GaussianModel

    g = torch.Generator().manual_seed(seed * 1_000_003 + n)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    nrm = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    tan = math.tan(math.radians(FOV_DEG) / 2)
    z = 2.0 + 6.0 * u(n)
    xn, yn = (u(n) * 1.2 - 0.1) * 2 - 1, (u(n) * 1.2 - 0.1) * 2 - 1  # normalised image coords
    means = torch.stack([xn * tan * z, yn * tan * z, z], dim=1)
    # pixel standard deviation at REF_SIZE: lognormal, median 0.7 px; 4% large, median 8 px
    sig_px = 0.7 * torch.exp(0.5 * nrm(n))
    big = u(n) < BIG_FRACTION
    sig_px[big] = 5.0 * torch.exp(0.5 * nrm(int(big.sum())))
    sig_px = sig_px.clamp(0.05, 30.0)
    f_ref = 0.5 * REF_SIZE / tan
    s_world = sig_px * z / f_ref
    log_scales = torch.log(s_world)[:, None] + 0.35 * nrm(n, 3)  # anisotropy
    quats = nrm(n, 4)
    quats = quats / quats.norm(dim=1, keepdim=True)
    op = 0.01 + 0.98 * u(n)
    logits = torch.log(op / (1 - op))
    sh = 0.05 * nrm(n, 16, 3)
    sh[:, 0] = (u(n, 3) - 0.5) * 3.0  # DC: colours over the whole range
    f = torch.float32
    return GaussianModel(means.to(f), quats.to(f), log_scales.to(f), logits.to(f), sh.to(f))


def make_camera(size: int):
    from photoreg.camera import Camera

    return Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), up=(0.0, -1.0, 0.0), fov_deg=FOV_DEG,
                          width=size, height=size)


def parse_count(s: str) -> int:
    s = s.strip().lower()
    mult = 1
    if s.endswith("k"):
        s, mult = s[:-1], 1000
    elif s.endswith("m"):
        s, mult = s[:-1], 1_000_000
    return int(float(s) * mult)


def fmt_count(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 else str(n)


# ------------------------------------------------------------------------------------------
# worker (one backend, one cell, fresh process)
# ------------------------------------------------------------------------------------------

def _status_kb():
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                k, v = line.split(":")
                out[k] = int(v.split()[0])
    return out


_LIBC = None


def _trim():
    global _LIBC
    gc.collect()
    try:
        if _LIBC is None:
            _LIBC = ctypes.CDLL("libc.so.6")
        _LIBC.malloc_trim(0)
    except OSError:
        pass


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def worker(spec: dict) -> dict:
    import numba
    import torch

    from photoreg.rendering import render
    from photoreg.rendering import numba_backend
    from photoreg.rendering.projection import project
    from photoreg.rendering.torch_backend import bin_gaussians, composite_tiled

    backend = spec["backend"]
    n, size = spec["n"], spec["size"]
    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
        numba.set_num_threads(spec["threads"])
    compositor = numba_backend.composite if backend == "numba" else composite_tiled

    # --- warm-up on a tiny scene: imports, numba kernels (disk cache), torch op dispatch
    numba_backend.warmup()
    tiny, tcam = make_scene(300, seed=99), make_camera(32)
    for t in (tiny.means, tiny.quats, tiny.log_scales, tiny.opacity_logits, tiny.sh):
        t.requires_grad_(True)
    for _ in range(2):
        o = render(tiny, tcam, backend=backend)
        (o.rgb.sum() + o.depth.sum()).backward()
    del tiny, tcam, o
    _trim()
    baseline_maxrss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    # --- the cell's scene
    model = make_scene(n)
    params = [model.means, model.quats, model.log_scales, model.opacity_logits, model.sh]
    for t in params:
        t.requires_grad_(True)
    cam = make_camera(size)
    gw = torch.Generator().manual_seed(7)
    w_rgb = torch.randn(size, size, 3, generator=gw)
    w_dep = 0.1 * torch.randn(size, size, generator=gw)
    with torch.no_grad():
        p = project(model.means, model.quats, model.log_scales, model.opacity_logits, model.sh, cam)
    proj = [p.means2d, p.conics, p.colors, p.opacities, p.depths]
    proj = [t.detach().clone().requires_grad_(True) for t in proj]
    radii = p.radii.detach().clone()
    r_live = radii[radii > 0]
    scene_info = dict(
        checksum=float(sum(float(t.detach().double().sum()) for t in params)),
        projected=int(p.means2d.shape[0]), live=int(r_live.numel()),
        radius_p50=float(r_live.median()) if r_live.numel() else 0.0,
        radius_p90=float(r_live.quantile(0.9)) if r_live.numel() else 0.0,
        radius_p99=float(r_live.quantile(0.99)) if r_live.numel() else 0.0,
        radius_max=float(r_live.max()) if r_live.numel() else 0.0,
    )
    _, offsets = bin_gaussians(p.means2d, p.radii, size, size, depths=p.depths)
    per_tile = (offsets[1:] - offsets[:-1]).double()
    scene_info.update(entries_mean=float(per_tile.mean()), entries_max=float(per_tile.max()))
    del p, offsets, per_tile

    def clear_grads():
        for t in params + proj:
            t.grad = None

    def run(mode):
        if mode == "render_fwd":
            out = render(model, cam, backend=backend)
            return out
        if mode == "render_fb":
            out = render(model, cam, backend=backend)
            loss = (out.rgb * w_rgb).sum() + (out.depth * w_dep).sum()
            loss.backward()
            return out
        if mode == "comp_fwd":
            return compositor(*proj, radii, size, size, None)
        if mode == "comp_fb":
            rgb, dep, alp = compositor(*proj, radii, size, size, None)
            loss = (rgb * w_rgb).sum() + (dep * w_dep).sum()
            loss.backward()
            return rgb
        raise ValueError(mode)

    # --- one group per process: "render" (render_fb, render_fwd) or "comp" (comp_fb, comp_fwd).
    # The first pass is forward+backward, the process's first pass at this size: its peak memory is
    # the "cold" reading (what a fresh process needs); later forward+backward passes give the "warm"
    # reading (steady state in an optimisation loop: the allocator reuses what it kept). Forward-only
    # passes come after it and their memory is not reported (retained memory would mask it).
    fb, fwd = ("render_fb", "render_fwd") if spec["group"] == "render" else ("comp_fb", "comp_fwd")
    clear_grads()
    _trim()
    base = _status_kb()["VmRSS"]
    use_hwm = _reset_peak()
    samples, warm_kb = {}, []
    t0 = time.perf_counter()
    out = run(fb)
    samples[fb] = [time.perf_counter() - t0]
    if use_hwm:
        cold_kb = _status_kb()["VmHWM"] - base
    else:  # ru_maxrss: a process-lifetime peak (see the module docstring)
        cold_kb = max(0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - max(base, baseline_maxrss_kb))
    del out

    # --- timings: the first pass (above; after the tiny warm-up, so nothing compiles in it) and
    # repeats up to a total that depends on how slow the first pass was; the median is reported
    def total_for(t1):
        if t1 < spec["fast_s"]:
            return spec["repeats"]
        if t1 < spec["slow_s"]:
            return spec["repeats_mid"]
        return spec["repeats_slow"] if t1 < spec["vslow_s"] else 1

    total = total_for(samples[fb][0])
    for mode in (fwd, fb):
        samples.setdefault(mode, [])
        while len(samples[mode]) < total:
            clear_grads()
            _trim()
            if use_hwm and mode == fb:
                _reset_peak()
            t0 = time.perf_counter()
            out = run(mode)
            samples[mode].append(time.perf_counter() - t0)
            if use_hwm and mode == fb:
                warm_kb.append(_status_kb()["VmHWM"] - base)
            del out
    clear_grads()
    return dict(backend=backend, n=n, size=size, group=spec["group"],
                times={m: statistics.median(v) for m, v in samples.items()},
                repeats={m: len(v) for m, v in samples.items()}, samples=samples,
                peak_cold_mib={fb: cold_kb / 1024.0},
                peak_warm_mib={fb: max(warm_kb) / 1024.0} if warm_kb else {},
                peak_method="VmHWM" if use_hwm else "ru_maxrss",
                scene=scene_info, torch_threads=torch.get_num_threads(),
                numba_threads=numba.get_num_threads(), numba_layer=numba.threading_layer())


def merge(parts: list[dict]) -> dict:
    """The results of one backend's groups in one cell, as one record."""
    out = dict(parts[0])
    out.pop("group", None)
    for key in ("times", "repeats", "samples", "peak_cold_mib", "peak_warm_mib"):
        out[key] = {k: v for p in parts for k, v in p[key].items()}
    out["scene_checksums"] = sorted({p["scene"]["checksum"] for p in parts})
    return out


def _child(spec, conn):
    try:
        conn.send(("ok", worker(spec)))
    except BaseException:  # noqa: BLE001 - reported to the parent
        import traceback

        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def run_worker_subprocess(spec: dict, timeout: float) -> dict:
    """Run `worker(spec)` in a fresh forked process (torch and numba are imported, not yet used, in
    the parent, so the child starts in a second or so instead of re-importing them; no thread pool
    exists yet at the fork). The thread variables were set in the parent before those imports."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(spec, send))
    proc.start()
    send.close()
    if not recv.poll(timeout):
        proc.kill()
        proc.join()
        raise RuntimeError(f"worker {spec} timed out after {timeout:g} s")
    status, payload = recv.recv()
    proc.join()
    if status != "ok":
        raise RuntimeError(f"worker {spec} failed:\n{payload}")
    return payload


# ------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------

def machine_info() -> dict:
    import numba
    import torch

    model = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        with open("/proc/meminfo") as fh:
            mem_gib = int(fh.readline().split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        mem_gib = float("nan")
    return dict(cpu=model, cores=os.cpu_count(), affinity=len(os.sched_getaffinity(0)),
                mem_gib=mem_gib, python=platform.python_version(), platform=platform.platform(),
                torch=torch.__version__, numba=numba.__version__,
                load=os.getloadavg())


def _ms(s):
    return f"{1000 * s:.0f}" if s >= 0.1 else f"{1000 * s:.1f}"


def _ratio(a, b):
    return f"{a / b:.1f}x" if b > 0 else "n/a"


def _mib(x):
    return f"{x:.0f}" if abs(x) >= 10 else f"{x:.1f}"


def _cells(results):
    cells = {}
    for r in results:
        cells.setdefault((r["n"], r["size"]), {})[r["backend"]] = r
    return cells


def tables(results: list[dict]) -> str:
    cells = _cells(results)
    keys = sorted(cells)
    lines = []

    def block(title, fwd, fb):
        lines.append(f"### {title}\n")
        lines.append("| Gaussians | px | fwd numba ms | fwd torch ms | fwd torch/numba | f+b numba ms | "
                     "f+b torch ms | f+b torch/numba | peak numba MiB | peak torch MiB | peak torch/numba | "
                     "warm peak numba / torch MiB | passes numba; torch |")
        lines.append("|" + "---|" * 13)
        for k in keys:
            c = cells[k]
            if not all(b in c for b in BACKENDS):
                continue
            nb_, tb_ = c["numba"], c["torch"]
            pn, pt = nb_["peak_cold_mib"][fb], tb_["peak_cold_mib"][fb]
            wn, wt = nb_["peak_warm_mib"].get(fb), tb_["peak_warm_mib"].get(fb)
            warm = f"{_mib(wn) if wn is not None else '-'} / {_mib(wt) if wt is not None else '-'}"
            lines.append("| " + " | ".join([
                fmt_count(k[0]), str(k[1]),
                _ms(nb_["times"][fwd]), _ms(tb_["times"][fwd]), _ratio(tb_["times"][fwd], nb_["times"][fwd]),
                _ms(nb_["times"][fb]), _ms(tb_["times"][fb]), _ratio(tb_["times"][fb], nb_["times"][fb]),
                _mib(pn), _mib(pt), _ratio(pt, pn) if pn > 0 else "n/a", warm,
                f"{nb_['repeats'][fwd]}/{nb_['repeats'][fb]}; {tb_['repeats'][fwd]}/{tb_['repeats'][fb]}",
            ]) + " |")
        lines.append("")

    block("Full `render()` path (projection + compositing)", "render_fwd", "render_fb")
    block("Compositing alone (the projected 2D Gaussians as leaf tensors)", "comp_fwd", "comp_fb")

    lines.append("### Scenes (after projection; the same model for both backends)\n")
    lines.append("| Gaussians | px | in frustum | live (radius > 0) | radius p50 / p90 / p99 / max px | "
                 "tile entries per tile, mean / max | model checksum |")
    lines.append("|---|---|---|---|---|---|---|")
    for k in keys:
        c = cells[k]
        s = next(iter(c.values()))["scene"]
        sums = {x for r in c.values() for x in r["scene_checksums"]}
        lines.append(f"| {fmt_count(k[0])} | {k[1]} | {s['projected']} | {s['live']} | "
                     f"{s['radius_p50']:.0f} / {s['radius_p90']:.0f} / {s['radius_p99']:.0f} / {s['radius_max']:.0f} | "
                     f"{s['entries_mean']:.0f} / {s['entries_max']:.0f} | "
                     f"{s['checksum']:.6g}{'' if len(sums) == 1 else ' (DIFFERS between runs!)'} |")
    lines.append("")
    return "\n".join(lines)


def summary(results: list[dict]) -> str:
    cells = _cells(results)
    full = [c for c in cells.values() if all(b in c for b in BACKENDS)]
    if not full:
        return ""
    out = []
    for title, modes in (("render() path", ("render_fwd", "render_fb")), ("compositing alone", ("comp_fwd", "comp_fb"))):
        ratios = [c["torch"]["times"][m] / c["numba"]["times"][m] for c in full for m in modes]
        fb = modes[1]
        mem = [(c["torch"]["peak_cold_mib"][fb], c["numba"]["peak_cold_mib"][fb]) for c in full]
        out.append(f"- {title}: torch/numba time ratio {min(ratios):.1f}x to {max(ratios):.1f}x; numba faster "
                   f"in {sum(r > 1 for r in ratios)} of {len(ratios)} (cell, fwd or f+b) measurements; numba's "
                   f"peak f+b memory no higher than torch's in {sum(n <= t for t, n in mem)} of {len(mem)} cells "
                   f"(torch/numba {min(t / n for t, n in mem):.0f}x to {max(t / n for t, n in mem):.0f}x).")
    head = cells.get((200_000, 256))
    if head and all(b in head for b in BACKENDS):
        t, n = head["torch"]["times"]["render_fb"], head["numba"]["times"]["render_fb"]
        tc, nc = head["torch"]["times"]["comp_fb"], head["numba"]["times"]["comp_fb"]
        out.append(f"- Headline, 200k Gaussians x 256 px, forward+backward: render() torch {_ms(t)} ms vs "
                   f"numba {_ms(n)} ms = **{t / n:.1f}x**; compositing alone {_ms(tc)} vs {_ms(nc)} ms = "
                   f"{tc / nc:.1f}x.")
    return "\n".join(out) + "\n"


def header(info: dict, args, wall_s: float) -> str:
    thr = ", ".join(f"{k}={v}" for k, v in info["env_threads"].items()) or "none set"
    if args.threads:
        thr_line = (f"`--threads {args.threads}`: torch.set_num_threads({args.threads}) and\n"
                    f"  numba.set_num_threads({args.threads}) in every worker, OMP_NUM_THREADS, MKL_NUM_THREADS and\n"
                    f"  NUMBA_NUM_THREADS set to {args.threads} (before the imports; as given to this run: {thr})")
    else:
        thr_line = f"`--threads 0`: the libraries' defaults; thread variables: {thr}"
    cmd = "python benchmarks/render.py" + ("" if not args.argv else " " + " ".join(args.argv))
    return f"""# Render benchmark: numba backend vs torch tile-binned baseline

Written by `{cmd}` on {info['date']} (whole run {wall_s / 60:.1f} min).

- Machine: {info['cpu']} (/proc/cpuinfo model name), {info['cores']} logical cores
  ({info['affinity']} usable), {info['mem_gib']:.0f} GiB RAM; {info['platform']}; Python {info['python']}.
  Load average at the start {info['load'][0]:.1f}, at the end {info['load_end'][0]:.1f}: the cores are
  shared with other jobs, so absolute times are noisy (easily 2x between runs); the two backends of
  a cell run back to back, so their ratio is steadier, but not exact.
- torch {info['torch']} ({info['torch_threads']} intra-op thread(s)), numba {info['numba']}
  ({info['numba_threads']} thread(s), threading layer {info['numba_layer']}), OMP_WAIT_POLICY
  {info.get('omp_wait_policy', 'unset')} (photoreg sets PASSIVE unless it is set). Threads: {thr_line}.
  One thread each is the script's default: this machine's 2 cores are shared with other jobs (load
  average 4 to 7 while this was developed), and 2 threads gave no gain there (a `--quick` check at
  50k Gaussians x 256 px, OMP_WAIT_POLICY=PASSIVE: render() f+b numba 743 ms / torch 10.7 s with 2
  threads, 611 ms / 7.0 s with 1, 678 ms / 5.5 s with the libraries' defaults); without passive
  waiting, 2 threads were several times slower for torch. On a quiet machine use `--threads 2`
  or `--threads 0`.
- Timed passes per measurement: {args.repeats} where the first forward+backward pass took under
  {args.fast_s:g} s, {args.repeats_mid} up to {args.slow_s:g} s, {args.repeats_slow} up to {args.vslow_s:g} s,
  1 beyond (as many forward-only passes as forward+backward ones); the first pass counts (it
  follows a warm-up on a tiny scene, so nothing compiles in it); each time is the median.
- Scene: `make_scene(n)` in this script: n Gaussians with centres over the view and a 10% margin
  around it at depths 2 to 8, in front of a 60 degree camera; at 256 px most have a standard deviation
  of 0.3 to 2 px, {100 * BIG_FRACTION:g}% are large (median 5 px, up to 30 px), anisotropic and randomly rotated
  (footprints double at 512 px and halve at 128: the same model seen by a higher-resolution camera);
  opacities uniform in (0.01, 0.99); SH degree 3; float32. The same seeded model for both backends and
  every image size (the scene table shows the footprints and the per-tile depth complexity).

What the columns are:

- **Gaussians / px**: model size and image size (square, width = height = px).
- **fwd ms**: wall time of one forward pass with the input tensors requiring grad (the autograd graph
  is recorded, as in an optimisation step), median of the passes.
- **f+b ms**: one forward pass, the loss sum(rgb * w) + sum(depth * w_d) (w, w_d fixed random weights;
  in the render() table depth is render()'s normalised depth, in the compositing table the
  accumulated depth the compositor returns), and the backward pass to every input tensor (all model
  tensors: means, quaternions, log-scales, opacity logits, SH; or all projected 2D tensors).
- **torch/numba**: the torch baseline's value divided by numba's (above 1: numba is faster / smaller).
- **peak MiB**: how much the resident memory (RSS) of the process rose during its first
  forward+backward pass over its value just before it (in a fresh process, after imports, the
  warm-up, building the scene, gc and malloc_trim): the memory one such pass needs at its peak, from
  the kernel's high-water mark (VmHWM, reset through /proc/self/clear_refs; method used:
  {info['peak_method']}), so torch's and numba's own buffers are all seen (tracemalloc would see
  neither). It includes the autograd graph of the torch projection in the render() table.
- **warm peak**: the same for the later forward+backward passes of the process, over the same
  baseline (the most any of them reached): the steady state of an optimisation loop, where the
  allocator reuses memory it kept. `-` where there was only one pass.
- **passes**: number of timed passes (fwd/f+b) behind each median.
- The **render() path** is `photoreg.render(model, camera, backend=...)`: frustum culling, EWA
  projection and SH colour in torch (the same code for both backends), then the backend's
  compositor. **Compositing alone** times the compositor on the projected 2D Gaussians (means2d,
  conics, colours, opacities, depths as leaf tensors; radii fixed).
- Each backend of each cell runs in two fresh processes (one for the render() path, one for
  compositing alone; forked before torch or numba did any work) on the same seeded scene (see the checksum column). The backends are
  `numba_backend.composite` (compiled, explicit backward) and `torch_backend.composite_tiled` (16x16
  tiles, depth chunks of 512, autograd). Forward-only memory is not reported: those passes follow the
  forward+backward one in the same process, whose retained memory would mask them.

"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="10k,50k,200k")
    ap.add_argument("--sizes", default="128,256,512")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--quick", action="store_true", help="fewer repeats: 3 / 2 / 1 instead of 5 / 3 / 2")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed passes per measurement where the first pass took under --fast-s (default 5)")
    ap.add_argument("--repeats-mid", type=int, default=None,
                    help="timed passes where the first pass took --fast-s to --slow-s (default 3)")
    ap.add_argument("--repeats-slow", type=int, default=None,
                    help="timed passes where the first pass took over --slow-s (default 2)")
    ap.add_argument("--fast-s", type=float, default=0.5)
    ap.add_argument("--slow-s", type=float, default=3.0)
    ap.add_argument("--very-slow-s", dest="vslow_s", type=float, default=15.0,
                    help="one pass only where the first forward+backward pass took longer")
    ap.add_argument("--threads", type=int, default=1,
                    help="threads for torch and numba alike (0: leave the libraries' defaults); see the notes")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per worker process")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    parent_threads = {k: os.environ[k] for k in THREAD_VARS if k in os.environ}
    if args.threads:  # before torch and numba are imported (the workers are forked from this process)
        for k in THREAD_VARS:
            os.environ[k] = str(args.threads)
    # photoreg first, as a user's program would: it sets OMP_WAIT_POLICY=PASSIVE (unless set) before
    # torch loads the OpenMP runtime. torch and numba are imported here and used only in the workers.
    import photoreg  # noqa: F401
    import photoreg.rendering  # noqa: F401
    import numba  # noqa: F401
    import torch  # noqa: F401
    args.argv = sys.argv[1:] if argv is None else list(argv)
    for name, full, quick in (("repeats", 5, 3), ("repeats_mid", 3, 2), ("repeats_slow", 2, 1)):
        if getattr(args, name) is None:
            setattr(args, name, quick if args.quick else full)
    counts = [parse_count(c) for c in args.counts.split(",") if c.strip()]
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    for b in backends:
        if b not in BACKENDS:
            ap.error(f"unknown backend {b!r}")

    info = machine_info()
    info["env_threads"] = parent_threads
    info["omp_wait_policy"] = os.environ.get("OMP_WAIT_POLICY", "unset")
    info["date"] = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    t_start = time.perf_counter()
    results = []
    for n in counts:
        for size in sizes:
            for b in backends:
                spec = dict(backend=b, n=n, size=size, threads=args.threads, repeats=args.repeats,
                            repeats_mid=args.repeats_mid, repeats_slow=args.repeats_slow,
                            fast_s=args.fast_s, slow_s=args.slow_s, vslow_s=args.vslow_s)
                t0 = time.perf_counter()
                r = merge([run_worker_subprocess(dict(spec, group=g), args.timeout) for g in GROUPS])
                results.append(r)
                tm, pk = r["times"], r["peak_cold_mib"]
                print(f"{fmt_count(n):>5s} x {size:3d} px {b:5s}: render fwd {_ms(tm['render_fwd']):>6s} ms, "
                      f"f+b {_ms(tm['render_fb']):>6s} ms | composite fwd {_ms(tm['comp_fwd']):>6s} ms, "
                      f"f+b {_ms(tm['comp_fb']):>6s} ms | peak f+b {_mib(pk['render_fb'])} / "
                      f"{_mib(pk['comp_fb'])} MiB ({time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - t_start
    info["load_end"] = os.getloadavg()
    info.update(torch_threads=results[0]["torch_threads"], numba_threads=results[0]["numba_threads"],
                numba_layer=results[0]["numba_layer"], peak_method=results[0]["peak_method"])
    text = header(info, args, wall) + "## Summary\n\n" + summary(results) + "\n## Tables\n\n" + tables(results)
    text += "\n<details><summary>raw results (JSON)</summary>\n\n```json\n" + json.dumps(results, indent=1) + "\n```\n</details>\n"
    print()
    print(summary(results))
    print(tables(results))
    if not args.no_write:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
