"""Forward-mode compositing: the image and its derivatives along a few parameter directions at once.

Photometric refinement has 7 unknowns and needs the full Jacobian of every pixel, which reverse
mode would give only at one backward pass per pixel. Carrying 7 tangents through one front-to-back
pass gives the exact Jacobian (of the smooth part of the image: thresholds and footprints are held
fixed, as they are in the backward pass) for about the cost of a few forward renders.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

import torch

from .numba_backend import _threads_for
from .torch_backend import TILE

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_EPS = 1e-4


@njit(parallel=True, cache=True)
def _jvp_kernel(means, conics, colors, opac, depths, half, dmeans, dconics, dcolors, ddepths,
                offsets, ids, width, height, tiles_x, tiles_y, tile, pix_index, out, dout, used):
    """out (n, 5): r g b depth_acc T_final of the n computed pixels; dout (n, P, 5): their tangents;
    used (N,) set to 1 for every Gaussian that reaches alpha >= 1/255 at a computed pixel before it
    stopped (the only ones the result depends on: a render of just those gives the same pixels).

    pix_index (H, W): the row of out for each computed pixel, -1 for pixels that are skipped.

    Per tile, Gaussians are visited front to back; each touches the tile's live pixels inside the
    bounding box of its alpha >= 1/255 ellipse (found by scanning the box or the live-pixel list,
    whichever is shorter, so a sparse pixel sample costs per sampled pixel). Per-pixel state lives
    in arrays of the tile's computed pixels; a tile without any is skipped, and a tile stops once
    all its pixels have stopped."""
    P = dmeans.shape[0]
    for t in prange(tiles_x * tiles_y):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        i0, j0 = ty * tile, tx * tile
        i1, j1 = min(height, i0 + tile), min(width, j0 + tile)
        tw = j1 - j0
        npix = (i1 - i0) * tw
        nl0 = 0
        for i in range(i0, i1):
            for j in range(j0, j1):
                if pix_index[i, j] >= 0:
                    nl0 += 1
        if nl0 == 0:
            continue
        si = np.empty(nl0, np.int64)
        sj = np.empty(nl0, np.int64)
        slot_of = np.full(npix, -1, np.int64)
        s = 0
        for i in range(i0, i1):
            for j in range(j0, j1):
                if pix_index[i, j] >= 0:
                    si[s] = i
                    sj[s] = j
                    slot_of[(i - i0) * tw + (j - j0)] = s
                    s += 1
        live = np.arange(nl0)
        n_list = nl0  # length of `live` (may hold finished slots until compacted)
        n_live = nl0
        done = np.zeros(nl0, np.bool_)
        cand = np.empty(nl0, np.int64)
        T = np.ones(nl0)
        C = np.zeros((nl0, 4))
        dT = np.zeros((nl0, P))
        dC = np.zeros((nl0, P, 4))
        ks = np.empty((P, 5))  # sigma's tangent at offset (dx, dy): k0 dx^2 + k1 dy^2 + k2 dx dy + k3 dx + k4 dy
        for k in range(offsets[t], offsets[t + 1]):
            if n_live == 0:
                break
            g = ids[k]
            hx = half[g, 0]
            if not hx >= 0.0:  # invisible (opacity < 1/255) or degenerate conic
                continue
            hy = half[g, 1]
            mx, my = means[g, 0], means[g, 1]
            r0 = max(i0, int(math.floor(my - hy - 0.5)))
            r1 = min(i1, int(math.ceil(my + hy + 0.5)) + 1)
            q0 = max(j0, int(math.floor(mx - hx - 0.5)))
            q1 = min(j1, int(math.ceil(mx + hx + 0.5)) + 1)
            if r0 >= r1 or q0 >= q1:
                continue
            nc = 0
            if n_live <= (r1 - r0) * (q1 - q0):
                if n_list > n_live:  # drop finished pixels from the list
                    m = 0
                    for li in range(n_list):
                        if not done[live[li]]:
                            live[m] = live[li]
                            m += 1
                    n_list = m
                for li in range(n_list):
                    s = live[li]
                    if si[s] >= r0 and si[s] < r1 and sj[s] >= q0 and sj[s] < q1:
                        cand[nc] = s
                        nc += 1
            else:
                for i in range(r0, r1):
                    for j in range(q0, q1):
                        s = slot_of[(i - i0) * tw + (j - j0)]
                        if s >= 0 and not done[s]:
                            cand[nc] = s
                            nc += 1
            if nc == 0:
                continue
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opac[g]
            col0, col1, col2, z = colors[g, 0], colors[g, 1], colors[g, 2], depths[g]
            have_ks = False
            for ci in range(nc):
                p = cand[ci]
                dy = si[p] + 0.5 - my
                dx = sj[p] + 0.5 - mx
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                if sigma < 0.0:
                    continue
                raw = o * math.exp(-sigma)
                alpha = min(ALPHA_MAX, raw)
                if alpha < ALPHA_MIN:
                    continue
                used[g] = 1  # benign race: every writer stores 1
                Tp = T[p]
                next_T = Tp * (1.0 - alpha)
                if next_T <= T_EPS:
                    done[p] = True
                    n_live -= 1
                    continue
                w = alpha * Tp
                one_m = 1.0 - alpha
                clamped = raw > ALPHA_MAX
                if not have_ks:  # once per Gaussian and tile, when a pixel first needs it
                    for q in range(P):
                        dmx, dmy = dmeans[q, g, 0], dmeans[q, g, 1]
                        ks[q, 0] = 0.5 * dconics[q, g, 0]
                        ks[q, 1] = 0.5 * dconics[q, g, 2]
                        ks[q, 2] = dconics[q, g, 1]
                        ks[q, 3] = -(a * dmx + b * dmy)
                        ks[q, 4] = -(b * dmx + c * dmy)
                    have_ks = True
                dxx, dyy, dxy = dx * dx, dy * dy, dx * dy
                for q in range(P):
                    if clamped:
                        da = 0.0
                    else:
                        ds = ks[q, 0] * dxx + ks[q, 1] * dyy + ks[q, 2] * dxy + ks[q, 3] * dx + ks[q, 4] * dy
                        da = -raw * ds
                    dTq = dT[p, q]
                    dw = da * Tp + alpha * dTq
                    dC[p, q, 0] += dw * col0 + w * dcolors[q, g, 0]
                    dC[p, q, 1] += dw * col1 + w * dcolors[q, g, 1]
                    dC[p, q, 2] += dw * col2 + w * dcolors[q, g, 2]
                    dC[p, q, 3] += dw * z + w * ddepths[q, g]
                    dT[p, q] = dTq * one_m - Tp * da
                C[p, 0] += w * col0
                C[p, 1] += w * col1
                C[p, 2] += w * col2
                C[p, 3] += w * z
                T[p] = next_T
        for p in range(nl0):
            r = pix_index[si[p], sj[p]]
            for m in range(4):
                out[r, m] = C[p, m]
            out[r, 4] = T[p]
            for q in range(P):
                for m in range(4):
                    dout[r, q, m] = dC[p, q, m]
                dout[r, q, 4] = dT[p, q]


def _tile_lists(means2d, radii, width, height, depths):
    from .numba_backend import tile_lists

    ids, offsets = tile_lists(torch.from_numpy(means2d), torch.from_numpy(radii), width, height,
                              depths=torch.from_numpy(depths))
    return ids.numpy(), offsets.numpy()


def composite_jvp_at(means2d, conics, colors, opacities, depths, radii, width, height,
                     d_means2d, d_conics, d_colors, d_depths, pix_index, n_pixels=None, used=None):
    """composite_jvp at the pixels pix_index >= 0 only, compactly: pixel with pix_index = r is row r.

    Returns (rgb (n, 3), depth_acc (n,), alpha (n,)) and tangents (n, P, 3), (n, P), (n, P) (black
    background). P may be 0 (a render of those pixels only). used: an (N,) uint8 array that gets 1
    for each Gaussian the pixels depend on (the same pixels come from those Gaussians alone)."""
    f = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    means2d, conics, colors, opacities, depths, radii = map(f, (means2d, conics, colors, opacities, depths, radii))
    d_means2d, d_conics, d_colors, d_depths = map(f, (d_means2d, d_conics, d_colors, d_depths))
    pix_index = np.ascontiguousarray(pix_index, dtype=np.int64)
    if pix_index.shape != (height, width):
        raise ValueError(f"pix_index has shape {pix_index.shape}, expected {(height, width)}")
    n = int(pix_index.max()) + 1 if n_pixels is None else int(n_pixels)
    ids, offsets = _tile_lists(means2d, radii, width, height, depths)
    tiles_x, tiles_y = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    P = d_means2d.shape[0]
    out = np.zeros((max(n, 0), 5))
    out[:, 4] = 1.0
    dout = np.zeros((max(n, 0), P, 5))
    # per Gaussian, the half extents of the box where alpha >= 1/255 is possible (NaN: never)
    a, b, c = conics[:, 0], conics[:, 1], conics[:, 2]
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        smax = np.log(opacities / ALPHA_MIN)  # alpha >= 1/255 needs sigma <= smax
        ok = (opacities >= ALPHA_MIN) & (det > 0.0)
        half = np.stack([np.sqrt(2.0 * smax * c / det), np.sqrt(2.0 * smax * a / det)], 1)
    half[~ok] = np.nan
    half = np.ascontiguousarray(half)
    with _threads_for(ids.shape[0] + n * (1 + P)):
        _jvp_kernel(means2d, conics, colors, opacities, depths, half, d_means2d, d_conics, d_colors, d_depths,
                    offsets, ids, width, height, tiles_x, tiles_y, TILE, pix_index, out, dout,
                    np.zeros(means2d.shape[0], np.uint8) if used is None else used)
    return (out[:, :3], out[:, 3], 1.0 - out[:, 4]), (dout[:, :, :3], dout[:, :, 3], -dout[:, :, 4])


def composite_jvp(means2d, conics, colors, opacities, depths, radii, width, height,
                  d_means2d, d_conics, d_colors, d_depths, background=None, pixel_mask=None):
    """Composite (numpy float64 inputs) and push P tangents through.

    pixel_mask (H, W) bool: compute only these pixels (the rest read C = 0, alpha = 0), for
    callers that use a subset of the image: the work is per pixel, so it shrinks with the mask
    (composite_jvp_at returns just those pixels, without the full-image arrays).

    d_* have a leading axis P (directions). Opacities are taken as fixed (a Sim(3) does not change
    them). Returns (rgb, depth_acc, alpha) and their tangents (P, ...), all numpy."""
    if pixel_mask is None:
        pixel_mask = np.ones((height, width), np.bool_)
    else:
        pixel_mask = np.asarray(pixel_mask, dtype=np.bool_)
        if pixel_mask.shape != (height, width):
            raise ValueError(f"pixel_mask has shape {pixel_mask.shape}, expected {(height, width)}")
    flat = np.flatnonzero(pixel_mask)
    pix_index = np.full(height * width, -1, np.int64)
    pix_index[flat] = np.arange(flat.size)
    (c_rgb, c_dacc, c_alpha), (d_rgb_c, d_dacc_c, d_alpha_c) = composite_jvp_at(
        means2d, conics, colors, opacities, depths, radii, width, height, d_means2d, d_conics, d_colors,
        d_depths, pix_index.reshape(height, width), n_pixels=flat.size)
    P = d_rgb_c.shape[1]
    rgb = np.zeros((height * width, 3))
    dacc = np.zeros(height * width)
    T = np.ones(height * width)
    rgb[flat], dacc[flat], T[flat] = c_rgb, c_dacc, 1.0 - c_alpha
    d_rgb = np.zeros((P, height * width, 3))
    d_dacc = np.zeros((P, height * width))
    d_alpha = np.zeros((P, height * width))
    d_rgb[:, flat] = np.moveaxis(d_rgb_c, 1, 0)
    d_dacc[:, flat] = d_dacc_c.T
    d_alpha[:, flat] = d_alpha_c.T
    bg = np.zeros(3) if background is None else np.asarray(background, dtype=np.float64)
    rgb = rgb + T[:, None] * bg
    d_rgb = d_rgb - d_alpha[..., None] * bg
    return ((rgb.reshape(height, width, 3), dacc.reshape(height, width), (1.0 - T).reshape(height, width)),
            (d_rgb.reshape(P, height, width, 3), d_dacc.reshape(P, height, width), d_alpha.reshape(P, height, width)))
