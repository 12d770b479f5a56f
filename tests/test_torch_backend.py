"""Regression tests for photoreg.rendering.torch_backend.

1. Tile rule: a Gaussian takes part in tile (tx, ty) iff its square footprint
   [mean - radius, mean + radius]^2 overlaps the tile's open square
   (16 tx, 16 (tx+1)) x (16 ty, 16 (ty+1)) -- the numba backend's rule. Tile rectangles used to be
   clamped into the image, so a footprint lying wholly outside it still took part in the nearest
   edge tiles, and a footprint ending exactly on a tile edge took part in the next tile too.
2. float32 with indefinite conics: sigma << 0 made exp(-sigma) overflow to inf, and torch.where's
   backward turned 0 * inf into NaN gradients.
"""

import math

import pytest
import torch

from photoreg.rendering import torch_backend as tb

F64, F32 = torch.float64, torch.float32
TILE = tb.TILE

try:
    from photoreg.rendering import numba_backend as nb

    HAVE_NUMBA, NUMBA_WHY = True, ""
except Exception as e:  # ImportError, or a broken module while it is being worked on
    nb, HAVE_NUMBA, NUMBA_WHY = None, False, f"photoreg.rendering.numba_backend does not import: {e!r}"

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason=NUMBA_WHY or "numba backend unavailable")
COMPOSITORS = {"tiled": tb.composite_tiled, "dense": tb.composite_dense}


def _scene(means, radii, conics=None, dtype=F64):
    """Broad isotropic Gaussians (std 8 px), opaque-ish, so alpha >= 1/255 reaches far beyond the
    footprint: only the tile rule keeps them out of the image."""
    n = len(means)
    means = torch.tensor(means, dtype=dtype)
    conics = torch.tensor([[1 / 64.0, 0.0, 1 / 64.0]] * n if conics is None else conics, dtype=dtype)
    colors = torch.linspace(0.2, 0.9, 3 * n, dtype=dtype).reshape(n, 3)
    opac = torch.full((n,), 0.9, dtype=dtype)
    depths = torch.arange(1, n + 1, dtype=dtype)
    return [means, conics, colors, opac, depths, torch.tensor(radii, dtype=dtype)]


def _grads(fn, scene, width, height, dtype=F64, bg=(0.1, 0.2, 0.3), seed=0):
    """Outputs and gradients of a random-weight loss w.r.t. means, conics, colours, opacities,
    depths and background."""
    means, conics, colors, opac, depths, radii = [t.detach().clone().to(dtype) for t in scene]
    bg = torch.tensor(bg, dtype=dtype)
    params = [means, conics, colors, opac, depths, bg]
    for p in params:
        p.requires_grad_(True)
    rgb, dep, alp = fn(means, conics, colors, opac, depths, radii, width, height, bg)
    g = torch.Generator().manual_seed(seed)
    wr = torch.randn(height, width, 3, generator=g, dtype=F64).to(dtype)
    wd = 0.1 * torch.randn(height, width, generator=g, dtype=F64).to(dtype)
    wa = torch.randn(height, width, generator=g, dtype=F64).to(dtype)
    loss = (rgb * wr).sum() + (dep * wd).sum() + (alp * wa).sum()
    grads = torch.autograd.grad(loss, params, allow_unused=True)  # unused: nothing takes part
    grads = [torch.zeros_like(p) if gr is None else gr for p, gr in zip(params, grads)]
    return (rgb.detach(), dep.detach(), alp.detach()), grads


# --------------------------------------------------------------------------------------------
# 1. tile rule
# --------------------------------------------------------------------------------------------

W, H = 40, 24  # 3 x 2 tiles; the last tile column is partial (pixels 32..39)

# footprints wholly outside the image (and outside every tile), each close enough that the
# Gaussian's alpha inside the image is well above 1/255
OFF_IMAGE = [
    ((-4.0, 10.0), 3.0),   # left, footprint [-7, -1]
    ((-3.0, 10.0), 3.0),   # left, footprint ends exactly on the image edge x = 0
    ((20.0, -2.5), 2.5),   # above, ends exactly on y = 0
    ((20.0, 34.0), 2.0),   # below the last tile row (tiles end at y = 32), touching it
    ((52.0, 10.0), 4.0),   # right of the last tile column (tiles end at x = 48)
    ((-5.0, -5.0), 4.0),   # diagonal corner
]


@pytest.mark.parametrize("name", list(COMPOSITORS))
@pytest.mark.parametrize("case", range(len(OFF_IMAGE)))
def test_footprint_wholly_off_image_contributes_nothing(name, case):
    (mx, my), r = OFF_IMAGE[case]
    scene = _scene([[mx, my]], [r])
    # the case really tests the tile rule: the Gaussian's alpha reaches into the image
    px, py = min(max(mx, 0.5), W - 0.5), min(max(my, 0.5), H - 0.5)
    assert 0.9 * math.exp(-0.5 * ((px - mx) ** 2 + (py - my) ** 2) / 64.0) > 0.1
    (rgb, dep, alp), grads = _grads(COMPOSITORS[name], scene, W, H)
    assert float(alp.abs().max()) == 0.0 and float(dep.abs().max()) == 0.0
    torch.testing.assert_close(rgb, torch.tensor([0.1, 0.2, 0.3], dtype=F64).expand(H, W, 3), rtol=0, atol=0)
    for g in grads[:5]:
        assert float(g.abs().max()) == 0.0
    ids, offsets = tb.bin_gaussians(scene[0], scene[5], W, H, depths=scene[4])
    assert ids.numel() == 0 and int(offsets[-1]) == 0


def test_footprint_touching_tile_edge_takes_no_part_in_the_next_tile():
    # footprints ending exactly on the inner tile edges x = 16 / x = 32 / y = 16, from either side
    cases = [((10.0, 8.0), 6.0, {0}), ((22.0, 8.0), 6.0, {1}), ((26.0, 8.0), 6.0, {1}),
             ((36.0, 8.0), 4.0, {2}), ((8.0, 12.0), 4.0, {0}), ((8.0, 20.0), 4.0, {3}),
             ((16.0, 16.0), 0.5, {0, 1, 3, 4})]
    for (mx, my), r, tiles in cases:
        m, rad = torch.tensor([[mx, my]], dtype=F64), torch.tensor([r], dtype=F64)
        ids, offsets = tb.bin_gaussians(m, rad, W, H, depths=torch.ones(1, dtype=F64))
        got = {t for t in range(offsets.numel() - 1) if offsets[t + 1] > offsets[t]}
        assert got == tiles, ((mx, my), r, got)


@needs_numba
def test_footprint_in_partial_tile_beyond_image_edge_matches_numba():
    # the rule is about tiles, not the image: a footprint right of the image (x >= 40) that still
    # overlaps the partial last tile column (32..48) takes part there, in both backends
    scene = _scene([[44.0, 10.0]], [3.0])
    out_nb, g_nb = _grads(nb.composite, scene, W, H)
    for fn in COMPOSITORS.values():
        out_t, g_t = _grads(fn, scene, W, H)
        assert float(out_t[2].max()) > 0.1
        for a, b in zip(out_nb + tuple(g_nb), out_t + tuple(g_t)):
            torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-12)


def _binning(means2d, radii, depths, width, height):
    """Per tile, the set of Gaussians taking part, from torch_backend."""
    ids, offsets = tb.bin_gaussians(means2d, radii, width, height, depths=depths)
    return [ids[offsets[t]:offsets[t + 1]].tolist() for t in range(offsets.numel() - 1)]


def _numba_binning(means2d, radii, depths, width, height):
    b = nb.bin_gaussians(means2d, radii, depths, width, height)
    order, offsets, ids = b["order"], b["offsets"], b["ids"]
    return [[int(order[k]) for k in ids[offsets[t]:offsets[t + 1]]] for t in range(len(offsets) - 1)]


def _grid_scene(seed, n, width, height, dtype):
    """Means and radii on a half-pixel grid, so footprints often end exactly on tile edges; many
    footprints partly or wholly outside the image; some culled or non-finite."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randint(-40, 2 * width + 40, (n, 2), generator=g).to(F64) / 2
    means[:, 1] = torch.randint(-40, 2 * height + 40, (n,), generator=g).to(F64) / 2
    radii = torch.randint(0, 30, (n,), generator=g).to(F64) / 2
    radii[:3] = torch.tensor([float("nan"), float("inf"), -1.0], dtype=F64)
    means[3, 0] = float("nan")
    depths = torch.rand(n, generator=g, dtype=F64) + 1.0
    return means.to(dtype), radii.to(dtype), depths.to(dtype)


@needs_numba
@pytest.mark.parametrize("dtype", [F64, F32])
@pytest.mark.parametrize("size", [(40, 24), (48, 32), (17, 33)])
def test_binning_identical_to_numba(dtype, size):
    width, height = size
    means, radii, depths = _grid_scene(1, 600, width, height, dtype)
    assert _binning(means, radii, depths, width, height) == _numba_binning(means, radii, depths, width, height)
    # and with generic (non-grid) float32 values, where float64 arithmetic on both sides matters
    g = torch.Generator().manual_seed(2)
    m = (torch.rand(2000, 2, generator=g, dtype=F64) * 1.4 - 0.2) * torch.tensor([width, height], dtype=F64)
    r = torch.rand(2000, generator=g, dtype=F64) * 12
    z = torch.rand(2000, generator=g, dtype=F64)
    m, r, z = m.to(dtype), r.to(dtype), z.to(dtype)
    assert _binning(m, r, z, width, height) == _numba_binning(m, r, z, width, height)


@needs_numba
@pytest.mark.parametrize("name", list(COMPOSITORS))
def test_off_image_scene_matches_numba(name):
    """Random broad Gaussians around (and outside) the image, nothing filtered: same images and
    gradients as numba."""
    g = torch.Generator().manual_seed(5)
    n = 120
    u = lambda *s: torch.rand(*s, generator=g, dtype=F64)  # noqa: E731
    means = torch.stack([u(n) * (W + 30) - 15, u(n) * (H + 30) - 15], dim=1)
    means[: n // 4] = torch.round(2 * means[: n // 4]) / 2  # some exactly on edges
    s = 2.0 + 4.0 * u(n, 2)
    conics = torch.stack([1 / s[:, 0] ** 2, 0.2 * (u(n) - 0.5) / (s[:, 0] * s[:, 1]), 1 / s[:, 1] ** 2], 1)
    colors = u(n, 3)
    opac = 0.05 + 0.95 * u(n)
    depths = 1.0 + 9.0 * u(n)
    radii = torch.ceil(2.0 * s.max(dim=1).values * u(n))  # often smaller than the visible extent
    radii[: n // 4] = torch.round(2 * radii[: n // 4]) / 2
    scene = [means, conics, colors, opac, depths, radii]
    off = ((means[:, 0] + radii <= 0) | (means[:, 1] + radii <= 0)
           | (means[:, 0] - radii >= 48) | (means[:, 1] - radii >= 32))
    assert int(off.sum()) > 5  # the scene really has footprints wholly outside the tiles
    out_nb, g_nb = _grads(nb.composite, scene, W, H)
    out_t, g_t = _grads(COMPOSITORS[name], scene, W, H)
    for a, b in zip(out_nb, out_t):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-9)
    for a, b in zip(g_nb, g_t):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-8 * float(a.abs().max()))


# --------------------------------------------------------------------------------------------
# 2. float32, indefinite conics
# --------------------------------------------------------------------------------------------

def _indefinite_scene():
    """Definite and indefinite conics; at pixels along the indefinite directions sigma goes far
    below -88, where float32 exp(-sigma) overflows."""
    means = [[20.0, 12.0], [10.0, 8.0], [30.0, 16.0], [18.0, 10.0], [25.0, 5.0]]
    conics = [[1.0, 2.0, 1.0],        # det = -3: sigma = -100 at (dx, dy) = (10, -10)
              [0.5, 0.0, -0.5],       # det < 0, a > 0, c < 0
              [-0.2, 0.0, -0.2],      # negative definite: sigma < 0 everywhere but the centre
              [0.05, 0.0, 0.08],      # ordinary definite ones, so something is drawn
              [0.1, 0.02, 0.1]]
    return _scene(means, [40.0] * 5, conics=conics)


@pytest.mark.parametrize("name", list(COMPOSITORS))
def test_float32_indefinite_conics_finite_gradients_equal_float64(name):
    scene = _indefinite_scene()
    m, cn = scene[0], scene[1]
    # the case really overflows: some pixel has sigma < -88.7 (log of float32 max)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=F64) + 0.5, torch.arange(W, dtype=F64) + 0.5, indexing="ij")
    dx, dy = xs.reshape(-1, 1) - m[:, 0], ys.reshape(-1, 1) - m[:, 1]
    sigma = 0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) + cn[:, 1] * dx * dy
    assert float(sigma.min()) < -89.0
    assert torch.isinf(torch.exp(-sigma.to(F32))).any()

    fn = COMPOSITORS[name]
    out64, g64 = _grads(fn, scene, W, H, F64)
    out32, g32 = _grads(fn, scene, W, H, F32)
    assert float(out64[2].max()) > 0.5  # something is drawn
    # Bound (float32 arithmetic against float64 on the same values): per pixel sigma, exp, a product of
    # at most K = 5 factors (1 - alpha) and a sum of K + 1 terms, each a few eps32 relative, so
    # |err| <= ~(4K + 8) eps32 * max(1, |v|) ~ 30 eps32; measured 2.1 eps32 (AMD EPYC). 1e-5 is
    # 168 eps32: a 5x margin over the bound, and a dropped/extra Gaussian (>= 1/255) still fails.
    # No alpha lies within rounding of a threshold: the drawn ones are broad and definite.
    for a, b in zip(out64, out32):
        assert torch.isfinite(b).all()
        torch.testing.assert_close(b.to(F64), a, rtol=0, atol=1e-5 * max(1.0, float(a.abs().max())))
    # gradients: measured <= 5e-7 of max|g|; 1e-4 is a 200x margin (float32 loss weights and K-term
    # sums of float32 products, cancelling, give no tighter uniform bound)
    for a, b in zip(g64, g32):
        assert torch.isfinite(b).all(), b
        torch.testing.assert_close(b.to(F64), a, rtol=1e-4, atol=1e-4 * float(a.abs().max()))
    # the indefinite Gaussians (sigma < 0 away from their centre pixel) get no NaN, and their
    # gradients are the float64 ones (zero where they are never composited)
    assert torch.isfinite(g32[1]).all() and torch.isfinite(g32[0]).all()


@needs_numba
def test_float32_indefinite_conics_match_numba():
    scene = _indefinite_scene()
    out_nb, g_nb = _grads(nb.composite, scene, W, H, F32)
    out_t, g_t = _grads(tb.composite_tiled, scene, W, H, F32)
    # not bitwise: numba composites in float64 and rounds once, torch_backend in float32. Bound: the
    # float32 one's error (<= ~30 eps32 * max(1, |v|), see above; depths reach 4.4) plus half an ulp,
    # i.e. ~1.3e-5 on depth in the worst case; measured 2 eps32 * max(1, |v|) = 5e-7. Scaled like the
    # test above (1e-5 * max(1, |v|)) so the bound fits on every output.
    for a, b in zip(out_nb, out_t):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-5 * max(1.0, float(a.abs().max())))
    for a, b in zip(g_nb, g_t):
        assert torch.isfinite(b).all()
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4 * float(a.abs().max()))
