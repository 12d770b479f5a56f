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

from .numba_backend import bin_gaussians

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_EPS = 1e-4


@njit(parallel=True, cache=True)
def _jvp_kernel(means, conics, colors, opac, depths, dmeans, dconics, dcolors, ddepths,
                offsets, ids, width, height, tiles_x, tiles_y, tile, out, dout):
    """out (H, W, 5): r g b depth_acc T_final;  dout (P, H, W, 5): their tangents."""
    P = dmeans.shape[0]
    for t in prange(tiles_x * tiles_y):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start, end = offsets[t], offsets[t + 1]
        for i in range(ty * tile, min(height, ty * tile + tile)):
            py = i + 0.5
            for j in range(tx * tile, min(width, tx * tile + tile)):
                px = j + 0.5
                T = 1.0
                C = np.zeros(4)
                dT = np.zeros(P)
                dC = np.zeros((P, 4))
                for k in range(start, end):
                    g = ids[k]
                    dx = px - means[g, 0]
                    dy = py - means[g, 1]
                    a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
                    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                    if sigma < 0.0:
                        continue
                    G = math.exp(-sigma)
                    raw = opac[g] * G
                    alpha = min(ALPHA_MAX, raw)
                    if alpha < ALPHA_MIN:
                        continue
                    next_T = T * (1.0 - alpha)
                    if next_T <= T_EPS:
                        break
                    w = alpha * T
                    col0, col1, col2, z = colors[g, 0], colors[g, 1], colors[g, 2], depths[g]
                    gx = a * dx + b * dy
                    gy = c * dy + b * dx
                    for q in range(P):
                        if raw > ALPHA_MAX:
                            da = 0.0
                        else:
                            ds = (0.5 * (dconics[q, g, 0] * dx * dx + dconics[q, g, 2] * dy * dy)
                                  + dconics[q, g, 1] * dx * dy - gx * dmeans[q, g, 0] - gy * dmeans[q, g, 1])
                            da = -raw * ds
                        dw = da * T + alpha * dT[q]
                        dC[q, 0] += dw * col0 + w * dcolors[q, g, 0]
                        dC[q, 1] += dw * col1 + w * dcolors[q, g, 1]
                        dC[q, 2] += dw * col2 + w * dcolors[q, g, 2]
                        dC[q, 3] += dw * z + w * ddepths[q, g]
                        dT[q] = dT[q] * (1.0 - alpha) - T * da
                    C[0] += w * col0
                    C[1] += w * col1
                    C[2] += w * col2
                    C[3] += w * z
                    T = next_T
                for m in range(4):
                    out[i, j, m] = C[m]
                out[i, j, 4] = T
                for q in range(P):
                    for m in range(4):
                        dout[q, i, j, m] = dC[q, m]
                    dout[q, i, j, 4] = dT[q]


def composite_jvp(means2d, conics, colors, opacities, depths, radii, width, height,
                  d_means2d, d_conics, d_colors, d_depths, background=None):
    """Composite (numpy float64 inputs) and push P tangents through.

    d_* have a leading axis P (directions). Opacities are taken as fixed (a Sim(3) does not change
    them). Returns (rgb, depth_acc, alpha) and their tangents (P, ...), all numpy."""
    f = lambda x: np.ascontiguousarray(x, dtype=np.float64)  # noqa: E731
    means2d, conics, colors, opacities, depths = map(f, (means2d, conics, colors, opacities, depths))
    d_means2d, d_conics, d_colors, d_depths = map(f, (d_means2d, d_conics, d_colors, d_depths))
    order = np.argsort(depths, kind="stable")  # front to back, as bin_gaussians expects
    means2d, conics, colors, opacities, depths = (x[order] for x in (means2d, conics, colors, opacities, depths))
    d_means2d, d_conics, d_colors, d_depths = (np.ascontiguousarray(x[:, order]) for x in (d_means2d, d_conics, d_colors, d_depths))
    b = bin_gaussians(means2d, f(radii)[order], width, height)
    P = d_means2d.shape[0]
    out = np.zeros((height, width, 5))
    dout = np.zeros((P, height, width, 5))
    _jvp_kernel(means2d, conics, colors, opacities, depths, d_means2d, d_conics, d_colors, d_depths,
                b["offsets"], b["ids"], width, height, b["tiles_x"], b["tiles_y"], 16, out, dout)
    bg = np.zeros(3) if background is None else np.asarray(background, dtype=np.float64)
    T, dT = out[..., 4], dout[..., 4]
    rgb = out[..., :3] + T[..., None] * bg
    d_rgb = dout[..., :3] + dT[..., None] * bg
    return (rgb, out[..., 3], 1.0 - T), (d_rgb, dout[..., 3], -dT)
