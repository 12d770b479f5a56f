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

from .torch_backend import TILE, bin_gaussians

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_EPS = 1e-4


@njit(parallel=True, cache=True)
def _jvp_kernel(means, conics, colors, opac, depths, dmeans, dconics, dcolors, ddepths,
                offsets, ids, width, height, tiles_x, tiles_y, tile, pixel_mask, out, dout):
    """out (H, W, 5): r g b depth_acc T_final;  dout (P, H, W, 5): their tangents.

    Pixels where pixel_mask is False are skipped (left at C = 0, T = 1).

    Per tile, Gaussians are visited front to back and each touches only the pixels of its
    alpha >= 1/255 ellipse's bounding box; per-pixel state lives in tile-sized arrays."""
    P = dmeans.shape[0]
    for t in prange(tiles_x * tiles_y):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        i0, j0 = ty * tile, tx * tile
        i1, j1 = min(height, i0 + tile), min(width, j0 + tile)
        tw = j1 - j0
        npix = (i1 - i0) * tw
        T = np.ones(npix)
        done = np.zeros(npix, np.bool_)
        for i in range(i0, i1):
            for j in range(j0, j1):
                done[(i - i0) * tw + (j - j0)] = not pixel_mask[i, j]
        C = np.zeros((npix, 4))
        dT = np.zeros((npix, P))
        dC = np.zeros((npix, P, 4))
        for k in range(offsets[t], offsets[t + 1]):
            g = ids[k]
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opac[g]
            if o < ALPHA_MIN:
                continue
            det = a * c - b * b
            if det <= 0.0:
                continue
            smax = math.log(o / ALPHA_MIN)  # alpha >= 1/255 needs sigma <= smax
            hx = math.sqrt(2.0 * smax * c / det)
            hy = math.sqrt(2.0 * smax * a / det)
            mx, my = means[g, 0], means[g, 1]
            r0 = max(i0, int(math.floor(my - hy - 0.5)))
            r1 = min(i1, int(math.ceil(my + hy + 0.5)) + 1)
            q0 = max(j0, int(math.floor(mx - hx - 0.5)))
            q1 = min(j1, int(math.ceil(mx + hx + 0.5)) + 1)
            col0, col1, col2, z = colors[g, 0], colors[g, 1], colors[g, 2], depths[g]
            for i in range(r0, r1):
                dy = i + 0.5 - my
                for j in range(q0, q1):
                    p = (i - i0) * tw + (j - j0)
                    if done[p]:
                        continue
                    dx = j + 0.5 - mx
                    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                    if sigma < 0.0:
                        continue
                    raw = o * math.exp(-sigma)
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    Tp = T[p]
                    next_T = Tp * (1.0 - alpha)
                    if next_T <= T_EPS:
                        done[p] = True
                        continue
                    w = alpha * Tp
                    gx = a * dx + b * dy
                    gy = c * dy + b * dx
                    for q in range(P):
                        if raw > ALPHA_MAX:
                            da = 0.0
                        else:
                            ds = (0.5 * (dconics[q, g, 0] * dx * dx + dconics[q, g, 2] * dy * dy)
                                  + dconics[q, g, 1] * dx * dy - gx * dmeans[q, g, 0] - gy * dmeans[q, g, 1])
                            da = -raw * ds
                        dw = da * Tp + alpha * dT[p, q]
                        dC[p, q, 0] += dw * col0 + w * dcolors[q, g, 0]
                        dC[p, q, 1] += dw * col1 + w * dcolors[q, g, 1]
                        dC[p, q, 2] += dw * col2 + w * dcolors[q, g, 2]
                        dC[p, q, 3] += dw * z + w * ddepths[q, g]
                        dT[p, q] = dT[p, q] * (1.0 - alpha) - Tp * da
                    C[p, 0] += w * col0
                    C[p, 1] += w * col1
                    C[p, 2] += w * col2
                    C[p, 3] += w * z
                    T[p] = next_T
        for i in range(i0, i1):
            for j in range(j0, j1):
                p = (i - i0) * tw + (j - j0)
                for m in range(4):
                    out[i, j, m] = C[p, m]
                out[i, j, 4] = T[p]
                for q in range(P):
                    for m in range(4):
                        dout[q, i, j, m] = dC[p, q, m]
                    dout[q, i, j, 4] = dT[p, q]


def composite_jvp(means2d, conics, colors, opacities, depths, radii, width, height,
                  d_means2d, d_conics, d_colors, d_depths, background=None, pixel_mask=None):
    """Composite (numpy float64 inputs) and push P tangents through.

    pixel_mask (H, W) bool: compute only these pixels (the rest read C = 0, alpha = 0), for
    callers that use a subset of the image: the work is per pixel, so it shrinks with the mask.

    d_* have a leading axis P (directions). Opacities are taken as fixed (a Sim(3) does not change
    them). Returns (rgb, depth_acc, alpha) and their tangents (P, ...), all numpy."""
    f = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    means2d, conics, colors, opacities, depths = map(f, (means2d, conics, colors, opacities, depths))
    d_means2d, d_conics, d_colors, d_depths = map(f, (d_means2d, d_conics, d_colors, d_depths))
    ids, offsets = bin_gaussians(torch.from_numpy(means2d), torch.from_numpy(f(radii)), width, height,
                                 depths=torch.from_numpy(depths))
    tiles_x, tiles_y = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    P = d_means2d.shape[0]
    if pixel_mask is None:
        pixel_mask = np.ones((height, width), np.bool_)
    else:
        pixel_mask = np.ascontiguousarray(pixel_mask, dtype=np.bool_)
        if pixel_mask.shape != (height, width):
            raise ValueError(f"pixel_mask has shape {pixel_mask.shape}, expected {(height, width)}")
    out = np.zeros((height, width, 5))
    dout = np.zeros((P, height, width, 5))
    _jvp_kernel(means2d, conics, colors, opacities, depths, d_means2d, d_conics, d_colors, d_depths,
                offsets.numpy(), ids.numpy(), width, height, tiles_x, tiles_y, TILE, pixel_mask, out, dout)
    bg = np.zeros(3) if background is None else np.asarray(background, dtype=np.float64)
    T, dT = out[..., 4], dout[..., 4]
    rgb = out[..., :3] + T[..., None] * bg
    d_rgb = dout[..., :3] + dT[..., None] * bg
    return (rgb, out[..., 3], 1.0 - T), (d_rgb, dout[..., 3], -dT)
