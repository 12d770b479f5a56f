"""Fast CPU Gaussian compositor (the alpha-blending stage of 3DGS rasterization) in numba.

The public entry point is :func:`composite`.  It takes already projected 2D Gaussians
(pixel-space means, conics of the inverse 2D covariance, colours, opacities, camera depths and
footprint radii) and alpha-composites them front to back into an RGB image, an (un-normalised)
depth image and an alpha image, with the same per-pixel rules as gsplat / INRIA 3DGS.

Pipeline (gsplat-like):

1. *Binning* (serial numba): per Gaussian, the rectangle of 16x16 tiles its square footprint
   ``[mean - radius, mean + radius]`` overlaps; a counting sort by tile of the Gaussians taken in
   depth order gives, per tile, a contiguous list of Gaussian ids sorted front to back
   (``offsets`` / ``ids``, the "intersection entries").
2. *Forward* (numba ``prange`` over tiles): per pixel, composite the tile's list, stop early when the
   transmittance would drop to 1e-4 or below; save the final transmittance and the index of the last
   composited entry.
3. *Backward* (numba ``prange`` over tiles): per pixel, walk back to front from the last composited
   entry, recovering the transmittance by division (as gsplat's ``rasterize_to_pixels`` backward),
   and accumulate gradients per intersection entry (race-free: one thread owns a tile); a serial,
   deterministic pass then sums them into per-Gaussian gradients.

No per-pixel autograd graph is built: :class:`CompositeFunction` is a ``torch.autograd.Function``
with the explicit backward.  Kernels are compiled lazily for float32 and float64 inputs (float64 is
what gradcheck uses) and cached on disk (``cache=True``).  Internally the per-pixel arithmetic is
done in float64 scalars for both input types; outputs and gradients come back in the input dtype.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

__all__ = ["composite", "CompositeFunction", "bin_gaussians", "warmup", "TILE_SIZE"]

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_EPS = 1e-4


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------

@njit(cache=True)
def _bin_kernel(means, radii, order, tiles_x, tiles_y, tile):
    """Counting sort of (tile, depth-rank) intersection entries.

    ``order`` is the depth order (front to back) of the Gaussians.  Returns ``offsets``
    (n_tiles + 1,) int64 and ``ids`` (M,) int32 such that the Gaussians of tile t are
    ``ids[offsets[t]:offsets[t+1]]`` front to back.  Tile ``t = ty * tiles_x + tx``.
    """
    n = means.shape[0]
    n_tiles = tiles_x * tiles_y
    rect = np.zeros((n, 4), np.int64)  # x0, x1, y0, y1 (half-open)
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in range(n):
        r = float(radii[g])
        mx = float(means[g, 0])
        my = float(means[g, 1])
        if not (r > 0.0) or not (math.isfinite(mx) and math.isfinite(my) and math.isfinite(r)):
            continue
        # tile tx takes part iff  mx - r < tile*(tx+1)  and  mx + r > tile*tx
        fx0 = math.floor((mx - r) / tile)
        fx1 = math.ceil((mx + r) / tile)
        fy0 = math.floor((my - r) / tile)
        fy1 = math.ceil((my + r) / tile)
        x0 = int(min(max(fx0, 0.0), float(tiles_x)))
        x1 = int(min(max(fx1, 0.0), float(tiles_x)))
        y0 = int(min(max(fy0, 0.0), float(tiles_y)))
        y1 = int(min(max(fy1, 0.0), float(tiles_y)))
        if x1 <= x0 or y1 <= y0:
            continue
        rect[g, 0] = x0
        rect[g, 1] = x1
        rect[g, 2] = y0
        rect[g, 3] = y1
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                counts[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    offsets = counts
    cursor = offsets[:n_tiles].copy()
    ids = np.empty(offsets[n_tiles], np.int32)
    for k in range(n):
        g = order[k]
        for ty in range(rect[g, 2], rect[g, 3]):
            for tx in range(rect[g, 0], rect[g, 1]):
                t = ty * tiles_x + tx
                ids[cursor[t]] = g
                cursor[t] += 1
    return offsets, ids


@njit(cache=True)
def _gather(means, conics, colors, opacities, depths, ids, start, end):
    cnt = end - start
    loc = np.empty((cnt, 10), np.float64)
    for k in range(cnt):
        g = ids[start + k]
        loc[k, 0] = means[g, 0]
        loc[k, 1] = means[g, 1]
        loc[k, 2] = conics[g, 0]
        loc[k, 3] = conics[g, 1]
        loc[k, 4] = conics[g, 2]
        loc[k, 5] = colors[g, 0]
        loc[k, 6] = colors[g, 1]
        loc[k, 7] = colors[g, 2]
        loc[k, 8] = opacities[g]
        loc[k, 9] = depths[g]
    return loc


@njit(parallel=True, cache=True)
def _forward_kernel(means, conics, colors, opacities, depths, background, offsets, ids,
                    width, height, tiles_x, tiles_y, tile, rgb, depth_out, t_final, last):
    n_tiles = tiles_x * tiles_y
    bg0 = float(background[0])
    bg1 = float(background[1])
    bg2 = float(background[2])
    for t in prange(n_tiles):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start = offsets[t]
        end = offsets[t + 1]
        loc = _gather(means, conics, colors, opacities, depths, ids, start, end)
        cnt = end - start
        i0 = ty * tile
        i1 = min(height, i0 + tile)
        j0 = tx * tile
        j1 = min(width, j0 + tile)
        for i in range(i0, i1):
            py = i + 0.5
            for j in range(j0, j1):
                px = j + 0.5
                T = 1.0
                c0 = 0.0
                c1 = 0.0
                c2 = 0.0
                dd = 0.0
                lk = -1
                for k in range(cnt):
                    dx = px - loc[k, 0]
                    dy = py - loc[k, 1]
                    sigma = 0.5 * (loc[k, 2] * dx * dx + loc[k, 4] * dy * dy) + loc[k, 3] * dx * dy
                    if sigma < 0.0:
                        continue
                    alpha = min(ALPHA_MAX, loc[k, 8] * math.exp(-sigma))
                    if alpha < ALPHA_MIN:
                        continue
                    next_t = T * (1.0 - alpha)
                    if next_t <= T_EPS:
                        break
                    w = alpha * T
                    c0 += w * loc[k, 5]
                    c1 += w * loc[k, 6]
                    c2 += w * loc[k, 7]
                    dd += w * loc[k, 9]
                    T = next_t
                    lk = k
                rgb[i, j, 0] = c0 + T * bg0
                rgb[i, j, 1] = c1 + T * bg1
                rgb[i, j, 2] = c2 + T * bg2
                depth_out[i, j] = dd
                t_final[i, j] = T
                last[i, j] = lk


@njit(parallel=True, cache=True)
def _backward_kernel(means, conics, colors, opacities, depths, background, offsets, ids,
                     width, height, tiles_x, tiles_y, tile, t_final, last,
                     g_rgb, g_depth, g_alpha, entry_grad):
    """Per intersection entry gradients: entry_grad[e] = d/d(mx, my, a, b, c, r, g, b, o, z)."""
    n_tiles = tiles_x * tiles_y
    bg0 = float(background[0])
    bg1 = float(background[1])
    bg2 = float(background[2])
    for t in prange(n_tiles):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start = offsets[t]
        end = offsets[t + 1]
        cnt = end - start
        if cnt == 0:
            continue
        loc = _gather(means, conics, colors, opacities, depths, ids, start, end)
        lg = np.zeros((cnt, 10), np.float64)
        i0 = ty * tile
        i1 = min(height, i0 + tile)
        j0 = tx * tile
        j1 = min(width, j0 + tile)
        for i in range(i0, i1):
            py = i + 0.5
            for j in range(j0, j1):
                lk = last[i, j]
                if lk < 0:
                    continue
                px = j + 0.5
                tf = float(t_final[i, j])
                gc0 = float(g_rgb[i, j, 0])
                gc1 = float(g_rgb[i, j, 1])
                gc2 = float(g_rgb[i, j, 2])
                gd = float(g_depth[i, j])
                ga = float(g_alpha[i, j])
                T = tf
                # colour / depth accumulated behind the current Gaussian (incl. background)
                a0 = tf * bg0
                a1 = tf * bg1
                a2 = tf * bg2
                ad = 0.0
                for k in range(lk, -1, -1):
                    dx = px - loc[k, 0]
                    dy = py - loc[k, 1]
                    sigma = 0.5 * (loc[k, 2] * dx * dx + loc[k, 4] * dy * dy) + loc[k, 3] * dx * dy
                    if sigma < 0.0:
                        continue
                    vis = math.exp(-sigma)
                    og = loc[k, 8] * vis
                    alpha = min(ALPHA_MAX, og)
                    if alpha < ALPHA_MIN:
                        continue
                    ra = 1.0 / (1.0 - alpha)
                    Tk = T * ra
                    w = alpha * Tk
                    cr = loc[k, 5]
                    cg = loc[k, 6]
                    cb = loc[k, 7]
                    z = loc[k, 9]
                    lg[k, 5] += w * gc0
                    lg[k, 6] += w * gc1
                    lg[k, 7] += w * gc2
                    lg[k, 9] += w * gd
                    v_alpha = (gc0 * (Tk * cr - a0 * ra) + gc1 * (Tk * cg - a1 * ra)
                               + gc2 * (Tk * cb - a2 * ra) + gd * (Tk * z - ad * ra)
                               + ga * tf * ra)
                    a0 += w * cr
                    a1 += w * cg
                    a2 += w * cb
                    ad += w * z
                    T = Tk
                    if og <= ALPHA_MAX:  # not clamped
                        lg[k, 8] += vis * v_alpha
                        v_sigma = -og * v_alpha
                        ca = loc[k, 2]
                        cbb = loc[k, 3]
                        cc = loc[k, 4]
                        lg[k, 0] -= v_sigma * (ca * dx + cbb * dy)
                        lg[k, 1] -= v_sigma * (cbb * dx + cc * dy)
                        lg[k, 2] += 0.5 * v_sigma * dx * dx
                        lg[k, 3] += v_sigma * dx * dy
                        lg[k, 4] += 0.5 * v_sigma * dy * dy
        for k in range(cnt):
            for q in range(10):
                entry_grad[start + k, q] = lg[k, q]


@njit(cache=True)
def _scatter_kernel(entry_grad, ids, n):
    out = np.zeros((n, 10), np.float64)
    for e in range(ids.shape[0]):
        g = ids[e]
        for q in range(10):
            out[g, q] += entry_grad[e, q]
    return out


# --------------------------------------------------------------------------------------------
# python wrappers
# --------------------------------------------------------------------------------------------

def _np(x, dtype):
    tdt = torch.float64 if dtype == np.float64 else torch.float32
    return np.ascontiguousarray(x.detach().to(device="cpu", dtype=tdt).numpy())


def bin_gaussians(means2d, radii, depths, width, height, tile=TILE_SIZE):
    """Tile binning.  Arguments are numpy arrays; returns (offsets, ids, tiles_x, tiles_y).

    Gaussians with ``radius <= 0`` (or non-finite mean / radius) are skipped.  Within a tile the
    Gaussians are ordered by depth ascending, ties by index (stable sort).
    """
    tiles_x = (int(width) + tile - 1) // tile
    tiles_y = (int(height) + tile - 1) // tile
    d = np.asarray(depths)
    # NaN depths sort last (numpy); stable so ties keep index order
    order = np.argsort(d, kind="stable").astype(np.int64)
    offsets, ids = _bin_kernel(means2d, radii, order, tiles_x, tiles_y, tile)
    return offsets, ids, tiles_x, tiles_y


def _float_dtype(*tensors):
    for t in tensors:
        if t is not None and t.dtype == torch.float64:
            return torch.float64
    return torch.float32


class CompositeFunction(torch.autograd.Function):
    """autograd wrapper: forward and explicit backward in numba."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, radii, width, height, background):
        width = int(width)
        height = int(height)
        tdtype = _float_dtype(means2d, conics, colors, opacities, depths, background)
        ndtype = np.float64 if tdtype == torch.float64 else np.float32
        device = means2d.device
        n = means2d.shape[0]
        m = _np(means2d.reshape(n, 2), ndtype)
        cn = _np(conics.reshape(n, 3), ndtype)
        col = _np(colors.reshape(n, 3), ndtype)
        op = _np(opacities.reshape(n), ndtype)
        dp = _np(depths.reshape(n), ndtype)
        rd = _np(radii.reshape(n), ndtype)
        if background is None:
            bg = np.zeros(3, ndtype)
        else:
            bg = _np(background.reshape(3), ndtype)

        offsets, ids, tiles_x, tiles_y = bin_gaussians(m, rd, dp, width, height)
        rgb = np.empty((height, width, 3), ndtype)
        dep = np.empty((height, width), ndtype)
        tf = np.empty((height, width), ndtype)
        last = np.empty((height, width), np.int32)
        if width > 0 and height > 0:
            _forward_kernel(m, cn, col, op, dp, bg, offsets, ids, width, height,
                            tiles_x, tiles_y, TILE_SIZE, rgb, dep, tf, last)

        ctx.saved = (m, cn, col, op, dp, bg, offsets, ids, tf, last, width, height,
                     tiles_x, tiles_y, n)
        ctx.has_bg = background is not None
        ctx.in_dtypes = tuple(x.dtype for x in (means2d, conics, colors, opacities, depths))
        ctx.in_shapes = tuple(x.shape for x in (means2d, conics, colors, opacities, depths))
        ctx.bg_dtype = background.dtype if background is not None else None
        ctx.device = device
        rgb_t = torch.from_numpy(rgb).to(device)
        dep_t = torch.from_numpy(dep).to(device)
        alpha_t = torch.from_numpy(1.0 - tf).to(device)
        return rgb_t, dep_t, alpha_t

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha):
        (m, cn, col, op, dp, bg, offsets, ids, tf, last, width, height,
         tiles_x, tiles_y, n) = ctx.saved
        ndtype = m.dtype
        tdtype = torch.float64 if ndtype == np.float64 else torch.float32
        needs = ctx.needs_input_grad

        def prep(g, shape):
            if g is None:
                return np.zeros(shape, ndtype)
            return _np(g.reshape(shape), ndtype)

        grb = prep(g_rgb, (height, width, 3))
        gdp = prep(g_depth, (height, width))
        gal = prep(g_alpha, (height, width))

        M = ids.shape[0]
        if M > 0 and width > 0 and height > 0 and any(needs[:5]):
            entry = np.empty((M, 10), ndtype)
            _backward_kernel(m, cn, col, op, dp, bg, offsets, ids, width, height,
                             tiles_x, tiles_y, TILE_SIZE, tf, last, grb, gdp, gal, entry)
            per = _scatter_kernel(entry, ids, n)
        else:
            per = np.zeros((n, 10), np.float64)
        per_t = torch.from_numpy(per)

        def out(sl, idx):
            if not needs[idx]:
                return None
            g = per_t[:, sl].to(dtype=ctx.in_dtypes[idx], device=ctx.device)
            return g.reshape(ctx.in_shapes[idx])

        gm = out(slice(0, 2), 0)
        gcn = out(slice(2, 5), 1)
        gcol = out(slice(5, 8), 2)
        gop = out(slice(8, 9), 3)
        gdz = out(slice(9, 10), 4)
        gbg = None
        if ctx.has_bg and needs[8]:
            gbg = (torch.from_numpy(tf.astype(np.float64))[..., None]
                   * torch.from_numpy(grb.astype(np.float64))).sum(dim=(0, 1))
            gbg = gbg.to(dtype=ctx.bg_dtype, device=ctx.device)
        return gm, gcn, gcol, gop, gdz, None, None, None, gbg


def composite(means2d, conics, colors, opacities, depths, radii, width, height, background=None):
    """Alpha-composite projected 2D Gaussians front to back (numba CPU backend).

    means2d (N,2) pixel coords (pixel (row i, col j) has centre (j+0.5, i+0.5));
    conics (N,3) = (a, b, c) of the inverse 2D covariance [[a, b], [b, c]];
    colors (N,3); opacities (N,) in [0,1]; depths (N,) camera z > 0 (sorting key, front to back,
    and the depth output); radii (N,) pixel radius of the square footprint, <= 0 means culled.
    background (3,) or None (= black).

    Returns rgb (H,W,3), depth (H,W) = sum_i T_i alpha_i z_i (not normalised by alpha) and
    alpha (H,W) = 1 - T_final, in float64 if any float input is float64, else float32.
    Differentiable w.r.t. means2d, conics, colors, opacities, depths and background.

    Per pixel (gsplat / INRIA 3DGS rules): sigma = 0.5*(a dx^2 + c dy^2) + b dx dy with
    d = pixel_centre - mean; skip if sigma < 0; alpha = min(0.99, opacity*exp(-sigma)); skip if
    alpha < 1/255; stop (without compositing it) once T*(1-alpha) <= 1e-4.  A Gaussian takes part
    in a 16x16 tile iff its footprint [mean-radius, mean+radius]^2 overlaps the tile (open
    intervals: touching edges do not count).
    """
    return CompositeFunction.apply(means2d, conics, colors, opacities, depths, radii,
                                   int(width), int(height), background)


_WARM = set()


def warmup(dtypes=(torch.float32,)):
    """Compile (or load from the on-disk cache) the kernels for the given dtypes, cheaply."""
    for dt in dtypes:
        if dt in _WARM:
            continue
        g = torch.Generator().manual_seed(0)
        n = 4
        means = (torch.rand(n, 2, generator=g, dtype=dt) * 20).requires_grad_(True)
        conics = torch.tensor([[0.3, 0.0, 0.3]], dtype=dt).repeat(n, 1).requires_grad_(True)
        colors = torch.rand(n, 3, generator=g, dtype=dt).requires_grad_(True)
        op = torch.full((n,), 0.5, dtype=dt).requires_grad_(True)
        z = torch.rand(n, generator=g, dtype=dt) + 1
        z.requires_grad_(True)
        r = torch.full((n,), 5.0, dtype=dt)
        bg = torch.zeros(3, dtype=dt, requires_grad=True)
        rgb, d, a = composite(means, conics, colors, op, z, r, 20, 18, bg)
        (rgb.sum() + d.sum() + a.sum()).backward()
        _WARM.add(dt)
