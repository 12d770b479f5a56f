"""Render benchmark: the numba CPU backend against the torch tile-binned baseline.

    python benchmarks/render.py                          # 10k/50k/200k Gaussians x 128/256/512 px
    python benchmarks/render.py --quick                  # fewer repeats
    python benchmarks/render.py --counts 10k --sizes 128,256 --out /tmp/render.md

For every cell (Gaussian count x square image size) and backend, a fresh subprocess builds the same
seeded scene, measures the peak memory of one pass of each kind, then times repeated passes (median).
Both backends of a cell run back to back. Prints the tables and writes benchmarks/results/render.md.

Peak memory: the increase of the process's resident set (RSS) during a pass over its value before
the first measured pass. The kernel's peak-RSS counter (VmHWM) is reset before each pass by writing 5
to /proc/self/clear_refs (after gc and malloc_trim), so each pass is read on its own, and torch's and
numba's allocations are all seen (tracemalloc would see neither). The passes run in an order where
each needs at least what the ones before it did, so memory the allocator kept from an earlier pass is
neither missed nor much over-counted. Where clear_refs is not writable, the growth of ru_maxrss (a
process-lifetime peak) over its value after warm-up is used: in that order, still each pass's peak.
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
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = ROOT / "benchmarks" / "results" / "render.md"
BACKENDS = ("numba", "torch")
MODES = ("render_fwd", "render_fb", "comp_fwd", "comp_fb")
MODES_BY_SIZE = ("comp_fwd", "comp_fb", "render_fwd", "render_fb")  # order of the memory passes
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
    from photoreg.rendering.torch_backend import composite_tiled

    backend = spec["backend"]
    n, size = spec["n"], spec["size"]
    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
        numba.set_num_threads(spec["threads"])
    modes = spec.get("modes") or list(MODES)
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
    del p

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

    # --- peak memory of the first pass of each kind, in an order where each pass needs at least
    # what the earlier ones did (comp fwd <= comp f+b, comp fwd <= render fwd <= render f+b), all
    # against one baseline taken before the first: memory the allocator kept from an earlier pass
    # and hands out again then still counts (a per-pass baseline would miss it), and a pass needs
    # less than a later one, so retained memory hardly inflates a later reading.
    order = [m for m in MODES_BY_SIZE if m in modes]
    clear_grads()
    _trim()
    base = _status_kb()["VmRSS"]
    use_hwm = _reset_peak()
    peak_kb, samples = {}, {}
    for mode in order:
        clear_grads()
        _trim()
        if use_hwm:
            _reset_peak()
        t0 = time.perf_counter()
        out = run(mode)
        samples[mode] = [time.perf_counter() - t0]
        if use_hwm:
            peak_kb[mode] = _status_kb()["VmHWM"] - base
        else:  # ru_maxrss: a process-lifetime peak (see the module docstring)
            peak_kb[mode] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - baseline_maxrss_kb
        del out
    clear_grads()
    _trim()

    # --- timings: the first pass (above; after the tiny warm-up, so nothing compiles in it) and
    # repeats up to a total that depends on how slow the first pass was; the median is reported
    for mode in order:
        t1 = samples[mode][0]
        total = spec["repeats"] if t1 < spec["fast_s"] else spec["repeats_mid"] if t1 < spec["slow_s"] \
            else spec["repeats_slow"]
        while len(samples[mode]) < total:
            clear_grads()
            t0 = time.perf_counter()
            out = run(mode)
            samples[mode].append(time.perf_counter() - t0)
            del out
    clear_grads()
    times = {m: statistics.median(v) for m, v in samples.items()}
    reps = {m: len(v) for m, v in samples.items()}
    first_s = {m: v[0] for m, v in samples.items()}
    return dict(backend=backend, n=n, size=size, times=times, repeats=reps, first_s=first_s, samples=samples,
                peak_mib={k: v / 1024.0 for k, v in peak_kb.items()}, peak_method="VmHWM" if use_hwm else "ru_maxrss",
                scene=scene_info, torch_threads=torch.get_num_threads(),
                numba_threads=numba.get_num_threads(), numba_layer=numba.threading_layer())


def run_worker_subprocess(spec: dict, timeout: float) -> dict:
    env = dict(os.environ)
    if spec.get("threads"):
        for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
            env[k] = str(spec["threads"])
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout, cwd=str(ROOT))
    if res.returncode != 0:
        raise RuntimeError(f"worker {spec} failed (exit {res.returncode}):\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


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
                env_threads={k: os.environ[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                        "NUMBA_NUM_THREADS") if k in os.environ},
                load=os.getloadavg())


def _ms(s):
    return f"{1000 * s:.0f}" if s >= 0.1 else f"{1000 * s:.1f}"


def _ratio(a, b):
    return f"{a / b:.1f}x" if b > 0 else "n/a"


def _mib(x):
    return f"{x:.0f}" if abs(x) >= 10 else f"{x:.1f}"


def tables(results: list[dict]) -> str:
    cells = {}
    for r in results:
        cells.setdefault((r["n"], r["size"]), {})[r["backend"]] = r
    keys = sorted(cells)
    lines = []

    def block(title, fwd, fb, mem_modes):
        lines.append(f"### {title}\n")
        lines.append("| Gaussians | px | fwd numba ms | fwd torch ms | fwd torch/numba | f+b numba ms | "
                     "f+b torch ms | f+b torch/numba | peak f+b numba MiB | peak f+b torch MiB | "
                     "peak torch/numba | peak fwd numba MiB | peak fwd torch MiB | repeats (numba; torch) |")
        lines.append("|" + "---|" * 14)
        for k in keys:
            c = cells[k]
            if not all(b in c for b in BACKENDS):
                continue
            nb_, tb_ = c["numba"], c["torch"]
            pf_n, pf_t = nb_["peak_mib"][mem_modes[1]], tb_["peak_mib"][mem_modes[1]]
            lines.append("| " + " | ".join([
                fmt_count(k[0]), str(k[1]),
                _ms(nb_["times"][fwd]), _ms(tb_["times"][fwd]), _ratio(tb_["times"][fwd], nb_["times"][fwd]),
                _ms(nb_["times"][fb]), _ms(tb_["times"][fb]), _ratio(tb_["times"][fb], nb_["times"][fb]),
                _mib(pf_n), _mib(pf_t), _ratio(pf_t, pf_n) if pf_n > 0 else "n/a",
                _mib(nb_["peak_mib"][mem_modes[0]]), _mib(tb_["peak_mib"][mem_modes[0]]),
                f"{nb_['repeats'][fwd]}/{nb_['repeats'][fb]}; {tb_['repeats'][fwd]}/{tb_['repeats'][fb]}",
            ]) + " |")
        lines.append("")

    block("Full `render()` path (projection + compositing)", "render_fwd", "render_fb", ("render_fwd", "render_fb"))
    block("Compositing alone (the projected 2D Gaussians as leaf tensors)", "comp_fwd", "comp_fb", ("comp_fwd", "comp_fb"))

    lines.append("### Scenes (after projection; the same model for both backends)\n")
    lines.append("| Gaussians | px | projected (in frustum) | live (radius > 0) | radius p50 / p90 / p99 / max px | model checksum |")
    lines.append("|---|---|---|---|---|---|")
    for k in keys:
        c = cells[k]
        s = next(iter(c.values()))["scene"]
        same = len({r["scene"]["checksum"] for r in c.values()}) == 1
        lines.append(f"| {fmt_count(k[0])} | {k[1]} | {s['projected']} | {s['live']} | "
                     f"{s['radius_p50']:.0f} / {s['radius_p90']:.0f} / {s['radius_p99']:.0f} / {s['radius_max']:.0f} | "
                     f"{s['checksum']:.6g}{'' if same else ' (DIFFERS between backends!)'} |")
    lines.append("")
    return "\n".join(lines)


def summary(results: list[dict]) -> str:
    cells = {}
    for r in results:
        cells.setdefault((r["n"], r["size"]), {})[r["backend"]] = r
    full = [c for c in cells.values() if all(b in c for b in BACKENDS)]
    if not full:
        return ""
    out = []
    for title, modes in (("render() path", ("render_fwd", "render_fb")), ("compositing alone", ("comp_fwd", "comp_fb"))):
        ratios = [c["torch"]["times"][m] / c["numba"]["times"][m] for c in full for m in modes]
        mem = [(c["torch"]["peak_mib"][m], c["numba"]["peak_mib"][m]) for c in full for m in modes]
        out.append(f"- {title}: torch/numba time ratio {min(ratios):.1f}x to {max(ratios):.1f}x "
                   f"(numba faster in {sum(r > 1 for r in ratios)} of {len(ratios)} fwd and f+b measurements); "
                   f"numba's peak memory is no higher than torch's in {sum(n <= t for t, n in mem)} of {len(mem)}.")
    head = cells.get((200_000, 256))
    if head and all(b in head for b in BACKENDS):
        t, n = head["torch"]["times"]["render_fb"], head["numba"]["times"]["render_fb"]
        out.append(f"- Headline, 200k Gaussians x 256 px, render() forward+backward: torch {_ms(t)} ms, "
                   f"numba {_ms(n)} ms: {t / n:.1f}x.")
    return "\n".join(out) + "\n"


def header(info: dict, args, wall_s: float) -> str:
    thr = ", ".join(f"{k}={v}" for k, v in info["env_threads"].items()) or "none set"
    return f"""# Render benchmark: numba backend vs torch tile-binned baseline

Written by `python benchmarks/render.py{' ' + ' '.join(args.argv) if args.argv else ''}` on {info['date']}
(whole run {wall_s / 60:.1f} min).

- Machine: {info['cpu']}, {info['cores']} logical cores ({info['affinity']} usable), {info['mem_gib']:.0f} GiB RAM;
  {info['platform']}; Python {info['python']}. Load average at the start {info['load'][0]:.1f}
  (the cores are shared with other jobs: timings are noisy, a few tens of percent).
- torch {info['torch']} (intra-op threads {info['torch_threads']}), numba {info['numba']}
  (threads {info['numba_threads']}, threading layer {info['numba_layer']}); thread variables: {thr}.
- Timed passes per measurement: {args.repeats} where the first pass took under {args.fast_s:g} s,
  {args.repeats_mid} up to {args.slow_s:g} s, {args.repeats_slow} beyond; the first pass counts (it
  follows a warm-up on a tiny scene, so nothing compiles in it); each time is the median.
  Peak memory method: {info['peak_method']}.

What the columns are:

- **Gaussians / px**: model size and image size (square, width = height = px; 60 degree field of view).
- **fwd ms**: wall time of one forward pass with the model tensors requiring grad (the autograd graph
  is recorded, as in an optimisation step), median of the repeats.
- **f+b ms**: forward, loss = sum(rgb * w) + sum(depth * w_d) (w, w_d fixed random weights; in the
  render() table depth is render()'s normalised depth, in the compositing table the accumulated
  depth the compositor returns), and backward to every input tensor (all model tensors: means,
  quaternions, log-scales, opacity logits, SH; or all projected 2D tensors).
- **torch/numba**: the torch baseline's value divided by numba's (above 1: numba is faster / smaller).
- **peak MiB**: peak resident memory during one pass minus the resident memory just before it
  (same process, after imports, warm-up, building the scene, gc and malloc_trim): the memory the pass
  itself needs at its peak, from the kernel's high-water mark, including torch and numba buffers.
- **repeats**: number of timed passes (fwd/f+b) behind each median.
- The **render() path** is `photoreg.render(model, camera, backend=...)`: frustum culling, EWA
  projection and SH colour in torch (the same code for both backends), then the backend's
  compositor. **Compositing alone** times the compositor on the already projected 2D Gaussians.
- Each backend of each cell runs in its own fresh subprocess, both on the same seeded scene (see
  the checksum column). The backends are `numba_backend.composite` (compiled, explicit backward) and
  `torch_backend.composite_tiled` (16x16 tiles, depth chunks of 512, autograd).

"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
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
    ap.add_argument("--threads", type=int, default=1,
                    help="threads for torch and numba alike (0: leave the libraries' defaults); see the notes")
    ap.add_argument("--timeout", type=float, default=1200.0, help="seconds per worker subprocess")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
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
    info["date"] = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    t_start = time.perf_counter()
    results = []
    for n in counts:
        for size in sizes:
            for b in backends:
                spec = dict(backend=b, n=n, size=size, threads=args.threads, repeats=args.repeats,
                            repeats_mid=args.repeats_mid, repeats_slow=args.repeats_slow,
                            fast_s=args.fast_s, slow_s=args.slow_s)
                t0 = time.perf_counter()
                r = run_worker_subprocess(spec, args.timeout)
                results.append(r)
                tm, pk = r["times"], r["peak_mib"]
                print(f"{fmt_count(n):>5s} x {size:3d} px {b:5s}: render fwd {_ms(tm['render_fwd']):>6s} ms, "
                      f"f+b {_ms(tm['render_fb']):>6s} ms | composite fwd {_ms(tm['comp_fwd']):>6s} ms, "
                      f"f+b {_ms(tm['comp_fb']):>6s} ms | peak f+b {_mib(pk['render_fb'])} MiB "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)
    wall = time.perf_counter() - t_start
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
