"""Tests for the numba CPU compositor (photoreg.rendering.numba_backend).

The reference here is a tiny dense (every pixel x every Gaussian) pure-torch compositor that uses
autograd; it implements the same rules, including the tile footprint test, independently of the
numba code and of photoreg.rendering.torch_backend.
"""
import math

import numpy as np
import pytest
import torch

nb = pytest.importorskip("photoreg.rendering.numba_backend")

TILE = 16


# ------------------------------------------------------------------------------------------
# dense reference
# ------------------------------------------------------------------------------------------

def _shifted_cumprod(x):
    ones = torch.ones_like(x[:, :1])
    return torch.cat([ones, torch.cumprod(x, dim=1)[:, :-1]], dim=1)


def dense_reference(means2d, conics, colors, opacities, depths, radii, width, height,
                    background=None, return_info=False):
    dt = means2d.dtype
    n = means2d.shape[0]
    if background is None:
        background = torch.zeros(3, dtype=dt)
    order = torch.argsort(depths.detach(), stable=True)
    m, cn, col = means2d[order], conics[order], colors[order]
    op, z, r = opacities[order], depths[order], radii[order].to(dt)
    ii, jj = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    px = (jj.reshape(-1, 1) + 0.5).to(dt)
    py = (ii.reshape(-1, 1) + 0.5).to(dt)
    dx = px - m[:, 0][None]
    dy = py - m[:, 1][None]
    sigma = 0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) + cn[:, 1] * dx * dy
    og = op[None] * torch.exp(-sigma)
    alpha = torch.clamp(og, max=0.99)
    with torch.no_grad():
        tx = (jj.reshape(-1, 1) // TILE)
        ty = (ii.reshape(-1, 1) // TILE)
        md = m.detach()
        x0 = torch.floor((md[:, 0] - r) / TILE)
        x1 = torch.ceil((md[:, 0] + r) / TILE)
        y0 = torch.floor((md[:, 1] - r) / TILE)
        y1 = torch.ceil((md[:, 1] + r) / TILE)
        in_tile = (r > 0)[None] & (tx >= x0) & (tx < x1) & (ty >= y0) & (ty < y1)
        incl = in_tile & (sigma >= 0) & (alpha >= 1.0 / 255.0)
        a_inc = torch.where(incl, alpha, torch.zeros_like(alpha))
        next_t = _shifted_cumprod(1 - a_inc) * (1 - a_inc)
        stop = incl & (next_t <= 1e-4)
        keep = incl & ~(torch.cumsum(stop.to(torch.int64), dim=1) > 0)
    a_k = torch.where(keep, alpha, torch.zeros_like(alpha))
    t_excl = _shifted_cumprod(1 - a_k)
    w = t_excl * a_k
    t_final = torch.prod(1 - a_k, dim=1)
    rgb = (w @ col + t_final[:, None] * background[None]).reshape(height, width, 3)
    depth = (w @ z).reshape(height, width)
    alpha_img = (1 - t_final).reshape(height, width)
    if return_info:
        info = dict(stop=stop, incl=incl, in_tile=in_tile, sigma=sigma.detach(), og=og.detach(),
                    next_t=next_t, keep=keep, n=n)
        return rgb, depth, alpha_img, info
    return rgb, depth, alpha_img


# ------------------------------------------------------------------------------------------
# scenes
# ------------------------------------------------------------------------------------------

def random_scene(seed, n=200, width=40, height=24, dtype=torch.float64, scale=(1.0, 6.0)):
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    means = torch.stack([u(n) * (width + 10) - 5, u(n) * (height + 10) - 5], dim=1)
    s = scale[0] + (scale[1] - scale[0]) * u(n, 2)
    th = u(n) * math.pi
    c, si = torch.cos(th), torch.sin(th)
    R = torch.stack([torch.stack([c, -si], -1), torch.stack([si, c], -1)], -2)
    cov = R @ torch.diag_embed(s ** 2) @ R.transpose(-1, -2)
    inv = torch.linalg.inv(cov)
    conics = torch.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], dim=1)
    # a few indefinite conics exercise the sigma < 0 skip
    bad = u(n) < 0.05
    conics[bad, 1] = 2.0 * torch.sqrt(conics[bad, 0] * conics[bad, 2])
    colors = u(n, 3)
    opac = 0.05 + 0.95 * u(n)
    opac[u(n) < 0.15] = 1.0  # saturate at the 0.99 clamp near the centre
    depths = 1.0 + 9.0 * u(n)
    radii = torch.ceil(3.0 * s.max(dim=1).values * (0.5 + u(n)))  # some footprints too small
    radii[u(n) < 0.1] = 0.0  # culled
    bg = u(3)
    out = [means, conics, colors, opac, depths, radii, bg]
    return [t.to(dtype) for t in out]


def _run(fn, scene, width, height, dtype, weights):
    means, conics, colors, opac, depths, radii, bg = [t.detach().clone().to(dtype) for t in scene]
    params = [means, conics, colors, opac, depths, bg]
    for p in params:
        p.requires_grad_(True)
    rgb, dep, alp = fn(means, conics, colors, opac, depths, radii, width, height, bg)
    wr, wd, wa = [w.to(dtype) for w in weights]
    loss = (rgb * wr).sum() + (dep * wd).sum() + (alp * wa).sum()
    grads = torch.autograd.grad(loss, params)
    return (rgb.detach(), dep.detach(), alp.detach()), grads


def _weights(seed, width, height):
    g = torch.Generator().manual_seed(1000 + seed)
    return (torch.randn(height, width, 3, generator=g, dtype=torch.float64),
            0.1 * torch.randn(height, width, generator=g, dtype=torch.float64),
            torch.randn(height, width, generator=g, dtype=torch.float64))


NAMES = ["means2d", "conics", "colors", "opacities", "depths", "background"]


@pytest.fixture(scope="module", autouse=True)
def _warm():
    nb.warmup()


# ------------------------------------------------------------------------------------------
# forward / gradients against the dense reference
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_dense_reference(seed):
    W, H = 40, 24
    scene = random_scene(seed, width=W, height=H)
    # scene really exercises early stop, the sigma<0 skip, the clamp and the tile footprint
    _, _, _, info = dense_reference(*scene[:6], W, H, scene[6], return_info=True)
    assert info["stop"].any()
    assert (info["in_tile"] & (info["sigma"] < 0)).any()
    assert (info["incl"] & (info["og"] > 0.99)).any()
    assert ((~info["in_tile"]) & (info["og"] >= 1 / 255) & (info["sigma"] >= 0)).any()

    weights = _weights(seed, W, H)
    ref_out, ref_g = _run(dense_reference, scene, W, H, torch.float64, weights)

    # float64 kernels: essentially exact
    out64, g64 = _run(nb.composite, scene, W, H, torch.float64, weights)
    for a, b in zip(out64, ref_out):
        assert a.dtype == torch.float64
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
    for name, a, b in zip(NAMES, g64, ref_g):
        scale = b.abs().max().item()
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-9 * scale, msg=name)

    # float32 inputs: the kernels convert them to float64 and do all per-pixel arithmetic there, then
    # round once to float32. The reference is the same float32 values in float64, so the bound is
    # half an ulp, <= eps32 * |v|, plus float64 error (~K * eps64 for K <= ~60 Gaussians a pixel:
    # negligible) -- on any CPU. 4 * eps32 * max|v| (1e-6 on depths ~5, 2.4e-7 on rgb) leaves room;
    # every decision (1/255, 0.99, 1e-4) is taken in float64 on the same values on both sides (the
    # nearest is 6e-7 relative from its threshold in these scenes, 1e9 float64 ulps).
    # Gradients: the loss weights are rounded to float32 for the float32 run (relative eps32 each),
    # so only a relative bound of a few eps32 * sum|w J| applies; measured <= 1e-7 of max|g|,
    # the 1e-4 tolerance is a 1000x margin (a wrong gradient term is O(1) relative).
    eps32 = 2.0 ** -24
    scene32 = [t.to(torch.float32) for t in scene]
    ref_out32, ref_g32 = _run(dense_reference, scene32, W, H, torch.float64, weights)
    out32, g32 = _run(nb.composite, scene32, W, H, torch.float32, weights)
    for a, b in zip(out32, ref_out32):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, rtol=0, atol=4 * eps32 * float(b.abs().max()))
    for name, a, b in zip(NAMES, g32, ref_g32):
        assert a.dtype == torch.float32
        scale = b.abs().max().item()
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-4 * scale, msg=name)


def test_gradcheck_finite_differences_float64():
    """Central finite differences (torch.autograd.gradcheck) on a tiny float64 scene chosen away
    from the 1/255, 0.99, sigma=0 and 1e-4 thresholds."""
    W, H = 20, 18  # 2 x 2 tiles, partial tiles
    means = torch.tensor([[4.0, 5.0], [14.0, 9.0], [9.5, 14.0], [17.0, 3.0], [6.0, 12.5]],
                         dtype=torch.float64)
    conics = torch.tensor([[0.012, 0.003, 0.010], [0.008, -0.002, 0.015], [0.02, 0.004, 0.009],
                           [0.010, 0.0, 0.010], [0.015, 0.005, 0.011]], dtype=torch.float64)
    colors = torch.tensor([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9], [0.7, 0.7, 0.2],
                           [0.4, 0.1, 0.6]], dtype=torch.float64)
    opac = torch.tensor([0.6, 0.5, 0.7, 0.4, 0.55], dtype=torch.float64)
    depths = torch.tensor([2.0, 3.0, 1.5, 4.0, 2.5], dtype=torch.float64)
    radii = torch.tensor([30.0, 30.0, 30.0, 8.0, 30.0], dtype=torch.float64)  # #3 only in tile 1
    bg = torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64)

    _, _, _, info = dense_reference(means, conics, colors, opac, depths, radii, W, H, bg,
                                    return_info=True)
    it = info["in_tile"]
    assert (conics[:, 0] * conics[:, 2] > conics[:, 1] ** 2).all()  # PD: no sigma < 0 skip
    assert (info["og"][it] > 1.5 / 255).all() and (info["og"][it] < 0.95).all()
    assert (info["next_t"][it] > 1e-3).all() and not info["stop"].any()
    assert not it.all()  # the small-footprint Gaussian is left out of some tiles

    inputs = [t.clone().requires_grad_(True) for t in (means, conics, colors, opac, depths)]

    def f(m, c, col, o, z, b):
        return nb.composite(m, c, col, o, z, radii, W, H, b)

    assert torch.autograd.gradcheck(f, (*inputs, bg.clone().requires_grad_(True)),
                                    eps=1e-6, atol=1e-6, rtol=1e-4)


# ------------------------------------------------------------------------------------------
# edge cases and API behaviour
# ------------------------------------------------------------------------------------------

def _empty_params(n, dtype=torch.float32):
    return (torch.zeros(n, 2, dtype=dtype, requires_grad=True),
            torch.zeros(n, 3, dtype=dtype, requires_grad=True),
            torch.zeros(n, 3, dtype=dtype, requires_grad=True),
            torch.zeros(n, dtype=dtype, requires_grad=True),
            torch.ones(n, dtype=dtype, requires_grad=True))


def test_no_gaussians():
    m, c, col, o, z = _empty_params(0)
    bg = torch.tensor([0.1, 0.2, 0.3], requires_grad=True)
    rgb, dep, alp = nb.composite(m, c, col, o, z, torch.zeros(0), 33, 17, bg)
    assert rgb.shape == (17, 33, 3) and dep.shape == (17, 33) and alp.shape == (17, 33)
    assert torch.equal(rgb, bg.detach().expand(17, 33, 3))
    assert (dep == 0).all() and (alp == 0).all()
    (rgb.sum() + dep.sum() + alp.sum()).backward()
    assert m.grad.shape == (0, 2)
    torch.testing.assert_close(bg.grad, torch.full((3,), 33.0 * 17.0))
    # background None = black
    rgb, _, _ = nb.composite(*_empty_params(0), torch.zeros(0), 5, 4)
    assert (rgb == 0).all()


def test_all_culled_or_offscreen():
    scene = random_scene(3, n=20)
    means, conics, colors, opac, depths, radii, bg = scene
    radii = radii.clone()
    radii[:10] = -1.0
    means = means.clone()
    means[10:] += 1000.0  # far outside the image
    means.requires_grad_(True)
    rgb, dep, alp = nb.composite(means, conics, colors, opac, depths, radii, 40, 24, bg)
    torch.testing.assert_close(rgb, bg.expand(24, 40, 3))
    assert (alp == 0).all()
    (rgb.sum() + alp.sum()).backward()
    assert (means.grad == 0).all()


def test_non_finite_gaussians_are_skipped():
    scene = random_scene(8, n=40, dtype=torch.float32)
    means, conics, colors, opac, depths, radii, bg = [t.clone() for t in scene]
    conics[0] = float("nan")
    means[1] = float("nan")
    radii[2] = float("inf")
    opac[3] = float("nan")
    out = nb.composite(means, conics, colors, opac, depths, radii, 40, 24, bg)
    keep = torch.arange(40) >= 4
    ref = nb.composite(*(t[keep] for t in (means, conics, colors, opac, depths, radii)), 40, 24, bg)
    for a, b in zip(out, ref):
        assert torch.isfinite(a).all()
        assert torch.equal(a, b)


def test_tile_footprint_rule():
    """A Gaussian only takes part in the tiles its square footprint overlaps."""
    dt = torch.float64
    means = torch.tensor([[10.0, 8.0]], dtype=dt)
    conics = torch.tensor([[0.001, 0.0, 0.001]], dtype=dt)  # very broad: alpha ~0.5 everywhere
    colors = torch.tensor([[1.0, 1.0, 1.0]], dtype=dt)
    opac = torch.tensor([0.6], dtype=dt)
    depths = torch.tensor([1.0], dtype=dt)
    radii = torch.tensor([5.9], dtype=dt)  # footprint x in [4.1, 15.9]: tile column 0 only
    _, _, alp = nb.composite(means, conics, colors, opac, depths, radii, 40, 20)
    assert (alp[:16, :16] > 0.3).all()
    assert (alp[:, 16:] == 0).all() and (alp[16:, :] == 0).all()
    radii = torch.tensor([6.0], dtype=dt)  # touches x = 16 exactly: still column 0 only
    _, _, alp = nb.composite(means, conics, colors, opac, depths, radii, 40, 20)
    assert (alp[:, 16:] == 0).all()
    radii = torch.tensor([6.1], dtype=dt)
    _, _, alp = nb.composite(means, conics, colors, opac, depths, radii, 40, 20)
    assert (alp[:16, 16:32] > 0.3).all() and (alp[:, 32:] == 0).all()


def test_deterministic_and_input_handling():
    scene = random_scene(4, n=100, dtype=torch.float32)
    means, conics, colors, opac, depths, radii, bg = scene
    # non-contiguous inputs, integer radii, no background
    means_nc = torch.cat([means, means], dim=1)[:, :2]
    assert not means_nc.is_contiguous()
    outs = []
    for _ in range(2):
        m = means_nc.clone().requires_grad_(True) if _ else means_nc.detach().requires_grad_(True)
        rgb, dep, alp = nb.composite(m, conics, colors, opac, depths, radii.to(torch.int32),
                                     40, 24)
        (rgb.sum() + dep.sum()).backward()
        outs.append((rgb, dep, alp, m.grad))
    for a, b in zip(*outs):
        assert torch.equal(a, b)
    ref = dense_reference(means.double(), conics.double(), colors.double(), opac.double(),
                          depths.double(), radii.double(), 40, 24)
    # float64 kernels rounded once to float32 (see test_matches_dense_reference): <= eps32 * max|rgb|
    torch.testing.assert_close(outs[0][0].double(), ref[0], rtol=0, atol=4 * 2.0 ** -24 * float(ref[0].abs().max()))


def test_parallel_matches_serial_bitwise(monkeypatch):
    """Large enough for the multi-threaded path; must equal the single-threaded run exactly
    (tiles are independent and the per-Gaussian gradient sums run in a fixed order)."""
    W, H = 160, 128
    scene = random_scene(6, n=4000, width=W, height=H, dtype=torch.float32, scale=(1.0, 4.0))
    weights = _weights(6, W, H)
    out_p, g_p = _run(nb.composite, scene, W, H, torch.float32, weights)
    monkeypatch.setattr(nb, "SERIAL_WORK", 1 << 62)
    out_s, g_s = _run(nb.composite, scene, W, H, torch.float32, weights)
    for a, b in zip(out_p + g_p, out_s + g_s):
        assert torch.equal(a, b)
    assert out_p[2].min() < 0.5 < out_p[2].max()


def test_depth_order_is_stable_argsort():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 50, 10000).astype(np.float32) * 0.25  # many ties
    d[rng.integers(0, 10000, 20)] = np.nan
    d[:3] = [-0.0, 0.0, -1.5]
    ref = np.argsort(np.where(d == 0, 0.0, d), kind="stable")
    for arr in (d, d.astype(np.float64)):
        assert np.array_equal(nb.depth_order(arr), ref)
    d64 = rng.random(5000) + 1.0  # not float32-representable
    d64[100:200] = d64[0]
    assert np.array_equal(nb.depth_order(d64), np.argsort(d64, kind="stable"))


def test_zero_size_image_and_partial_requires_grad():
    scene = random_scene(7, n=30, dtype=torch.float32)
    means, conics, colors, opac, depths, radii, bg = scene
    rgb, dep, alp = nb.composite(means, conics, colors, opac, depths, radii, 0, 7)
    assert rgb.shape == (7, 0, 3) and dep.shape == (7, 0) and alp.shape == (7, 0)
    m = means.clone().requires_grad_(True)
    rgb, dep, alp = nb.composite(m, conics, colors, opac, depths, radii, 40, 24)
    assert rgb.dtype == torch.float32 and not colors.requires_grad
    rgb.sum().backward()
    assert m.grad is not None and m.grad.abs().sum() > 0


def test_agrees_with_torch_backend_if_present():
    tb = pytest.importorskip("photoreg.rendering.torch_backend")
    W, H = 40, 24
    scene = random_scene(5, width=W, height=H, dtype=torch.float64)
    means, radii = scene[0], scene[5].clone()
    # torch_backend clamps tile rectangles into the image, so a footprint lying wholly outside the
    # image still lands in an edge tile there; keep only footprints that overlap the image.
    outside = ((means[:, 0] + radii <= 0) | (means[:, 0] - radii >= W)
               | (means[:, 1] + radii <= 0) | (means[:, 1] - radii >= H))
    radii[outside] = 0.0
    tiled = list(scene)
    tiled[5] = radii
    # composite_dense has no footprint test: give every live Gaussian a footprint covering the image
    dense = list(scene)
    dense[5] = torch.where(radii > 0, torch.full_like(radii, 1000.0), radii)
    weights = _weights(5, W, H)
    for fname, sc in (("composite_tiled", tiled), ("composite_dense", dense)):
        fn = getattr(tb, fname, None)
        if fn is None:
            continue
        out_nb, g_nb = _run(nb.composite, sc, W, H, torch.float64, weights)
        out_t, g_t = _run(fn, sc, W, H, torch.float64, weights)
        for a, b in zip(out_nb, out_t):
            torch.testing.assert_close(a, b.to(a.dtype), rtol=0, atol=1e-9, msg=fname)
        for name, a, b in zip(NAMES, g_nb, g_t):
            scale = b.abs().max().item()
            torch.testing.assert_close(a, b.to(a.dtype), rtol=1e-6, atol=1e-8 * scale,
                                       msg=f"{fname}:{name}")


def test_kernels_on_disk_sees_a_cold_cache(tmp_path):
    """In an empty numba cache (NUMBA_CACHE_DIR) the late kernels are reported missing (so register
    says it is compiling them); a cached function is reported missing before its first call and present
    after it (the call writes its cache entry)."""
    import os
    import subprocess
    import sys

    (tmp_path / "tiny_kernel.py").write_text("from numba import njit\n\n\n@njit(cache=True)\n"
                                              "def plus_one(x):\n    return x + 1\n")
    code = ("import sys\nsys.path.insert(0, sys.argv[1])\nimport tiny_kernel\n"
            "from photoreg.rendering.kernel_cache import kernels_on_disk, late_kernels\n"
            "before = kernels_on_disk([tiny_kernel.plus_one])\ntiny_kernel.plus_one(1)\n"
            "print(kernels_on_disk(late_kernels()), before, kernels_on_disk([tiny_kernel.plus_one]))\n")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "False", "True"]


_CHILD = """
import torch
from photoreg.demo.scene import make_room
from photoreg.geometry.sim3 import Sim3
from photoreg.registration.refine import refine
from photoreg.registration.views import choose_viewpoints
from photoreg.rendering import jvp, numba_backend, projection

room = make_room(seed=0, n_gaussians=3000)[0]
cams, _ = choose_viewpoints(room, n=2, width=32, height=24)
ext = float((room.means.max(0).values - room.means.min(0).values).norm())
one = Sim3(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
refine(room, room, one, cams, pivot=room.means.mean(0).double(), extent=ext, widths=(32,), max_iters=1)
g = torch.Generator().manual_seed(0)
x = [(torch.rand(8, 2, generator=g) * 16).requires_grad_(True), torch.tensor([[0.3, 0.0, 0.3]]).repeat(8, 1),
     torch.rand(8, 3, generator=g).requires_grad_(True), torch.full((8,), 0.5), torch.rand(8, generator=g) + 1,
     torch.full((8,), 5.0)]
numba_backend.composite(*x, 16, 16, None)[0].sum().backward()
for k in (projection._project_full_kernel, jvp._jvp_kernel, projection._project_fd_kernel,
          numba_backend._backward_kernel):
    f64 = lambda c: sum(n for sig, n in c.items() if "float64" in str(sig[0]))
    print(k.py_func.__name__, f64(k.stats.cache_hits), f64(k.stats.cache_misses))
"""


def test_background_compile_fills_the_cache_a_registration_reads(tmp_path):
    """What `python -m photoreg.rendering.kernel_cache` (the first run's helper process) compiles is what
    the refinement and the fusion then load: in a process on the same (fresh) cache, a real refinement
    and a real backward pass find every float64 late kernel in the cache and compile none of them
    (numba's own per-dispatcher hit and miss counts are the oracle)."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    r = subprocess.run([sys.executable, "-m", "photoreg.rendering.kernel_cache"], env=env, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.strip().splitlines()]
    assert [name for name, _, _ in rows] == ["_project_full_kernel", "_jvp_kernel", "_project_fd_kernel",
                                             "_backward_kernel"]
    for name, hits, misses in rows:
        assert int(hits) >= 1 and int(misses) == 0, (name, hits, misses)
