"""Fast CPU Gaussian compositor (the alpha-blending stage of 3DGS rasterization) in numba.

The public entry point is :func:`composite`.  It takes already projected 2D Gaussians
(pixel-space means, conics of the inverse 2D covariance, colours, opacities, camera depths and
footprint radii) and alpha-composites them front to back into an RGB image, an (un-normalised)
depth image and an alpha image, with the same per-pixel rules as gsplat / INRIA 3DGS.

Pipeline (gsplat-like):

0. *Sort and pack*: Gaussians are sorted by depth once (ties by index) and packed, in that order,
   into one (N, 16) float64 table (one contiguous row per Gaussian, see ``_P_*``), together with
   per-Gaussian bounds of the region where alpha can reach 1/255.
1. *Binning* (numba, parallel stable counting sort): per Gaussian the rectangle of 16x16 tiles
   its square footprint ``[mean - radius, mean + radius]`` overlaps; per tile a contiguous list of
   Gaussians front to back (``offsets`` / ``ids``: the "intersection entries").
2. *Forward* (numba ``prange`` over tiles): each tile walks its list front to back and blends each
   Gaussian into the tile's pixels that can see it; a pixel stops before the Gaussian that would
   bring its transmittance to 1e-4 or below, a tile stops when all its pixels have.  The final
   transmittance and the index of the last composited entry are saved per pixel.
3. *Backward* (numba ``prange`` over tiles): back to front from the last composited entry,
   recovering the transmittance by division (as gsplat's ``rasterize_to_pixels`` backward);
   gradients are written per intersection entry (race-free: one thread owns a tile) and then
   summed per Gaussian in a fixed order, so results are deterministic.

No per-pixel autograd graph is built: :class:`CompositeFunction` is a ``torch.autograd.Function``
with the explicit backward.  The kernels work on float64 arrays only (inputs are converted; the
per-pixel arithmetic is float64 whatever the input dtype), so they are compiled once, and cached on
disk (``cache=True``): the first call in a fresh checkout compiles for roughly 15-30 s, later
processes load the cache in about a second.  Outputs and gradients come back in the input dtype:
float64 if any float input is float64, else float32.
"""
from __future__ import annotations

import contextlib
import math

import numba
import numpy as np
import torch
from numba import njit, prange

__all__ = ["composite", "CompositeFunction", "depth_order", "bin_gaussians", "warmup", "TILE_SIZE"]

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_EPS = 1e-4

# columns of the packed per-Gaussian table
_P_MX, _P_MY, _P_A, _P_B, _P_C, _P_R, _P_G, _P_BL, _P_OP, _P_Z = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9
_P_HX, _P_HY, _P_SMAX, _P_DET, _P_INVA, _P_RAD = 10, 11, 12, 13, 14, 15
_P_COLS = 16


# --------------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------------

@njit(parallel=True, cache=True)
def _pack_kernel(means, conics, colors, opacities, depths, radii, order):
    """Row k of the result = the k-th Gaussian front to back (index order[k]).

    Besides the inputs it holds bounds of where alpha >= 1/255 is possible: that needs
    sigma <= ln(255 o) = smax (stored with a small margin); for a positive definite conic the
    region is an ellipse with half-extents hx, hy in x and y (det = a c - b^2 > 0).  Other conics
    get infinite extents and det = -1 (whole tiles are scanned).  Opacities below 1/255 can never
    reach the threshold: smax = -1 marks them."""
    n = order.shape[0]
    P = np.empty((n, _P_COLS), np.float64)
    for k in prange(n):
        g = order[k]
        o = opacities[g]
        a = conics[g, 0]
        b = conics[g, 1]
        c = conics[g, 2]
        P[k, _P_MX] = means[g, 0]
        P[k, _P_MY] = means[g, 1]
        P[k, _P_A] = a
        P[k, _P_B] = b
        P[k, _P_C] = c
        P[k, _P_R] = colors[g, 0]
        P[k, _P_G] = colors[g, 1]
        P[k, _P_BL] = colors[g, 2]
        P[k, _P_OP] = o
        P[k, _P_Z] = depths[g]
        P[k, _P_RAD] = radii[g]
        if not (o >= ALPHA_MIN):
            P[k, _P_HX] = 0.0
            P[k, _P_HY] = 0.0
            P[k, _P_SMAX] = -1.0
            P[k, _P_DET] = -1.0
            P[k, _P_INVA] = 0.0
            continue
        smax = math.log(o / ALPHA_MIN)
        smax = smax + 1e-6 + 1e-9 * abs(smax)
        det = a * c - b * b
        if a > 0.0 and c > 0.0 and det > 0.0:
            hx = math.sqrt(2.0 * smax * c / det)
            hy = math.sqrt(2.0 * smax * a / det)
            inva = 1.0 / a
        else:
            hx = np.inf
            hy = np.inf
            det = -1.0
            inva = 0.0
        P[k, _P_HX] = hx
        P[k, _P_HY] = hy
        P[k, _P_SMAX] = smax
        P[k, _P_DET] = det
        P[k, _P_INVA] = inva
    return P


@njit(parallel=True, cache=True)
def _bin_kernel(P, tiles_x, tiles_y, tile, n_chunks):
    """Stable counting sort of the (tile, Gaussian) intersection entries, in parallel chunks.

    Rows of P are in depth order (row index = depth rank).  Returns

    * ``offsets`` (n_tiles + 1,) int64 and ``ids`` (M,) int32: the Gaussians of tile t, front to
      back, are ``ids[offsets[t]:offsets[t+1]]`` (tile ``t = ty * tiles_x + tx``), ascending;
    * ``slot`` (M,) int64: for each (tile-major) entry its position in the Gaussian-major layout,
      where Gaussian k owns slots ``goff[k]:goff[k+1]``;
    * ``goff`` (N + 1,) int64.

    The result does not depend on ``n_chunks``.
    """
    n = P.shape[0]
    n_tiles = tiles_x * tiles_y
    rect = np.zeros((n, 4), np.int64)  # per Gaussian: x0, x1, y0, y1 (half-open tile ranges)
    ntk = np.zeros(n, np.int64)
    chunk = (n + n_chunks - 1) // n_chunks
    hist = np.zeros((n_chunks, n_tiles), np.int64)
    for ch in prange(n_chunks):
        for k in range(ch * chunk, min(n, (ch + 1) * chunk)):
            r = P[k, _P_RAD]
            mx = P[k, _P_MX]
            my = P[k, _P_MY]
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
            rect[k, 0] = x0
            rect[k, 1] = x1
            rect[k, 2] = y0
            rect[k, 3] = y1
            ntk[k] = (x1 - x0) * (y1 - y0)
            for ty in range(y0, y1):
                for tx in range(x0, x1):
                    hist[ch, ty * tiles_x + tx] += 1
    goff = np.zeros(n + 1, np.int64)
    for k in range(n):
        goff[k + 1] = goff[k] + ntk[k]
    offsets = np.zeros(n_tiles + 1, np.int64)
    base = np.empty((n_chunks, n_tiles), np.int64)
    for t in range(n_tiles):
        acc = offsets[t]
        for ch in range(n_chunks):
            base[ch, t] = acc
            acc += hist[ch, t]
        offsets[t + 1] = acc
    m_total = offsets[n_tiles]
    ids = np.empty(m_total, np.int32)
    slot = np.empty(m_total, np.int64)
    for ch in prange(n_chunks):
        cur = base[ch].copy()
        for k in range(ch * chunk, min(n, (ch + 1) * chunk)):
            s = goff[k]
            for ty in range(rect[k, 2], rect[k, 3]):
                for tx in range(rect[k, 0], rect[k, 1]):
                    t = ty * tiles_x + tx
                    e = cur[t]
                    ids[e] = k
                    slot[e] = s
                    s += 1
                    cur[t] = e + 1
    return offsets, ids, slot, goff


@njit(cache=True)
def _pixel_box(mx, my, hx, hy, i0, i1, j0, j1):
    """Pixel rows [r0, r1) and columns [q0, q1) of the tile [i0,i1)x[j0,j1) that can see the
    Gaussian (one pixel of slack on each side)."""
    if not (hx < 1e15 and hy < 1e15 and abs(mx) < 1e15 and abs(my) < 1e15):
        return i0, i1, j0, j1
    q0 = max(float(j0), math.floor(mx - hx - 1.0))
    q1 = min(float(j1), math.ceil(mx + hx + 1.0))
    r0 = max(float(i0), math.floor(my - hy - 1.0))
    r1 = min(float(i1), math.ceil(my + hy + 1.0))
    if q1 <= q0 or r1 <= r0:
        return i0, i0, j0, j0
    return int(r0), int(r1), int(q0), int(q1)


@njit(cache=True)
def _row_span(dy, mx, cb, det, inva, smax, q0, q1):
    """Columns [lo, hi) of [q0, q1) where sigma <= smax can hold on a row at offset dy (one pixel
    of slack each side); the whole range if the conic is not positive definite."""
    if det <= 0.0:
        return q0, q1
    disc = 2.0 * smax - det * inva * dy * dy  # (2 a smax - det dy^2) / a
    if disc < 0.0:
        return q0, q0
    sq = math.sqrt(disc * inva)  # sqrt(2 a smax - det dy^2) / a
    # dx = px - mx in [(-b dy)/a - sq, (-b dy)/a + sq];  column j has px = j + 0.5
    xc = mx - cb * dy * inva - 0.5
    x_lo = xc - sq
    x_hi = xc + sq
    if not (abs(x_lo) < 1e15 and abs(x_hi) < 1e15):
        return q0, q1
    lo = max(float(q0), math.floor(x_lo) - 1.0)
    hi = min(float(q1), math.ceil(x_hi) + 2.0)
    if hi <= lo:
        return q0, q0
    return int(lo), int(hi)


@njit(parallel=True, cache=True)
def _forward_kernel(P, background, offsets, ids, tile_order, width, height, tiles_x, tile,
                    rgb, depth_out, t_final, last):
    bg0 = background[0]
    bg1 = background[1]
    bg2 = background[2]
    for it in prange(tile_order.shape[0]):
        t = tile_order[it]
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start = offsets[t]
        end = offsets[t + 1]
        i0 = ty * tile
        i1 = min(height, i0 + tile)
        j0 = tx * tile
        j1 = min(width, j0 + tile)
        tw = j1 - j0
        npix = (i1 - i0) * tw
        T = np.ones(npix, np.float64)
        C = np.zeros((npix, 4), np.float64)  # r, g, b, depth
        lk = np.full(npix, -1, np.int32)
        done = np.zeros(npix, np.bool_)
        n_done = 0
        for k in range(end - start):
            g = ids[start + k]
            smax = P[g, _P_SMAX]
            if smax < 0.0:
                continue
            mx = P[g, _P_MX]
            my = P[g, _P_MY]
            r0, r1, q0, q1 = _pixel_box(mx, my, P[g, _P_HX], P[g, _P_HY], i0, i1, j0, j1)
            if r1 <= r0:
                continue
            ca = P[g, _P_A]
            cb = P[g, _P_B]
            cc = P[g, _P_C]
            o = P[g, _P_OP]
            cr = P[g, _P_R]
            cg = P[g, _P_G]
            cbl = P[g, _P_BL]
            z = P[g, _P_Z]
            det = P[g, _P_DET]
            inva = P[g, _P_INVA]
            for i in range(r0, r1):
                dy = (i + 0.5) - my
                base = (i - i0) * tw - j0
                s0, s1 = _row_span(dy, mx, cb, det, inva, smax, q0, q1)
                for j in range(s0, s1):
                    p = base + j
                    if done[p]:
                        continue
                    dx = (j + 0.5) - mx
                    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if not (sigma >= 0.0 and sigma <= smax):  # also skips NaN
                        continue
                    alpha = min(ALPHA_MAX, o * math.exp(-sigma))
                    if alpha < ALPHA_MIN:
                        continue
                    Tp = T[p]
                    next_t = Tp * (1.0 - alpha)
                    if next_t <= T_EPS:
                        done[p] = True
                        n_done += 1
                        continue
                    w = alpha * Tp
                    C[p, 0] += w * cr
                    C[p, 1] += w * cg
                    C[p, 2] += w * cbl
                    C[p, 3] += w * z
                    T[p] = next_t
                    lk[p] = k
            if n_done == npix:
                break
        for i in range(i0, i1):
            for j in range(j0, j1):
                p = (i - i0) * tw + (j - j0)
                Tp = T[p]
                rgb[i, j, 0] = C[p, 0] + Tp * bg0
                rgb[i, j, 1] = C[p, 1] + Tp * bg1
                rgb[i, j, 2] = C[p, 2] + Tp * bg2
                depth_out[i, j] = C[p, 3]
                t_final[i, j] = Tp
                last[i, j] = lk[p]


@njit(parallel=True, cache=True)
def _backward_kernel(P, background, offsets, ids, slot, tile_order, width, height, tiles_x, tile,
                     t_final, last, g_rgb, g_depth, g_alpha, entry_grad):
    """Per intersection entry gradients, entry_grad[slot[e]] = dL/d(mx, my, a, b, c, r, g, b, o, z)
    for tile-major entry e (stored in the Gaussian-major layout, see _bin_kernel).

    entry_grad must be zero-initialised.  Each tile walks its list back to front from its last
    composited entry; per pixel the transmittance before a Gaussian is recovered by division."""
    bg0 = background[0]
    bg1 = background[1]
    bg2 = background[2]
    for it in prange(tile_order.shape[0]):
        t = tile_order[it]
        ty = t // tiles_x
        tx = t - ty * tiles_x
        start = offsets[t]
        i0 = ty * tile
        i1 = min(height, i0 + tile)
        j0 = tx * tile
        j1 = min(width, j0 + tile)
        tw = j1 - j0
        npix = (i1 - i0) * tw
        T = np.empty(npix, np.float64)
        A = np.zeros((npix, 4), np.float64)  # colour and depth accumulated behind (incl. bg)
        G = np.empty((npix, 6), np.float64)  # dL/d(r, g, b, depth), dL/dalpha * T_final
        lk = np.empty(npix, np.int32)
        kmax = -1
        for i in range(i0, i1):
            for j in range(j0, j1):
                p = (i - i0) * tw + (j - j0)
                tf = t_final[i, j]
                T[p] = tf
                A[p, 0] = tf * bg0
                A[p, 1] = tf * bg1
                A[p, 2] = tf * bg2
                G[p, 0] = g_rgb[i, j, 0]
                G[p, 1] = g_rgb[i, j, 1]
                G[p, 2] = g_rgb[i, j, 2]
                G[p, 3] = g_depth[i, j]
                G[p, 4] = g_alpha[i, j] * tf
                lk[p] = last[i, j]
                kmax = max(kmax, last[i, j])
        for k in range(kmax, -1, -1):
            g = ids[start + k]
            smax = P[g, _P_SMAX]
            if smax < 0.0:
                continue
            mx = P[g, _P_MX]
            my = P[g, _P_MY]
            r0, r1, q0, q1 = _pixel_box(mx, my, P[g, _P_HX], P[g, _P_HY], i0, i1, j0, j1)
            if r1 <= r0:
                continue
            ca = P[g, _P_A]
            cb = P[g, _P_B]
            cc = P[g, _P_C]
            o = P[g, _P_OP]
            cr = P[g, _P_R]
            cg = P[g, _P_G]
            cbl = P[g, _P_BL]
            z = P[g, _P_Z]
            det = P[g, _P_DET]
            inva = P[g, _P_INVA]
            v_mx = 0.0
            v_my = 0.0
            v_a = 0.0
            v_b = 0.0
            v_c = 0.0
            v_r = 0.0
            v_g = 0.0
            v_bl = 0.0
            v_o = 0.0
            v_z = 0.0
            for i in range(r0, r1):
                dy = (i + 0.5) - my
                base = (i - i0) * tw - j0
                s0, s1 = _row_span(dy, mx, cb, det, inva, smax, q0, q1)
                for j in range(s0, s1):
                    p = base + j
                    if lk[p] < k:
                        continue
                    dx = (j + 0.5) - mx
                    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if not (sigma >= 0.0 and sigma <= smax):  # also skips NaN
                        continue
                    vis = math.exp(-sigma)
                    og = o * vis
                    alpha = min(ALPHA_MAX, og)
                    if alpha < ALPHA_MIN:
                        continue
                    ra = 1.0 / (1.0 - alpha)
                    Tk = T[p] * ra
                    w = alpha * Tk
                    gc0 = G[p, 0]
                    gc1 = G[p, 1]
                    gc2 = G[p, 2]
                    gd = G[p, 3]
                    v_r += w * gc0
                    v_g += w * gc1
                    v_bl += w * gc2
                    v_z += w * gd
                    # d(rgb, depth, alpha)/d alpha_k: T_k x_k - (what lies behind) / (1 - alpha_k)
                    v_alpha = (Tk * (gc0 * cr + gc1 * cg + gc2 * cbl + gd * z)
                               - ra * (gc0 * A[p, 0] + gc1 * A[p, 1] + gc2 * A[p, 2]
                                       + gd * A[p, 3] - G[p, 4]))
                    A[p, 0] += w * cr
                    A[p, 1] += w * cg
                    A[p, 2] += w * cbl
                    A[p, 3] += w * z
                    T[p] = Tk
                    if og <= ALPHA_MAX:  # not clamped
                        v_o += vis * v_alpha
                        v_sigma = -og * v_alpha
                        v_mx -= v_sigma * (ca * dx + cb * dy)
                        v_my -= v_sigma * (cb * dx + cc * dy)
                        v_a += 0.5 * v_sigma * dx * dx
                        v_b += v_sigma * dx * dy
                        v_c += 0.5 * v_sigma * dy * dy
            e = slot[start + k]
            entry_grad[e, 0] = v_mx
            entry_grad[e, 1] = v_my
            entry_grad[e, 2] = v_a
            entry_grad[e, 3] = v_b
            entry_grad[e, 4] = v_c
            entry_grad[e, 5] = v_r
            entry_grad[e, 6] = v_g
            entry_grad[e, 7] = v_bl
            entry_grad[e, 8] = v_o
            entry_grad[e, 9] = v_z


@njit(parallel=True, cache=True)
def _scatter_kernel(entry_grad, goff, order):
    """Per-Gaussian gradients (original indexing): segmented sums of the Gaussian-major entry
    gradients, in a fixed order, so the result is deterministic."""
    n = order.shape[0]
    out = np.zeros((n, 10), np.float64)
    for k in prange(n):
        g = order[k]
        for s in range(goff[k], goff[k + 1]):
            for q in range(10):
                out[g, q] += entry_grad[s, q]
    return out


# --------------------------------------------------------------------------------------------
# python wrappers
# --------------------------------------------------------------------------------------------

_N_CHUNKS = 16
# below this much work (4 x Gaussians + pixels, or entries + pixels) the kernels run on one
# thread: starting the thread team costs more than it saves, far more on oversubscribed cores
SERIAL_WORK = 1 << 15


@contextlib.contextmanager
def _threads_for(work):
    if work >= SERIAL_WORK:
        yield
        return
    prev = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(prev)


def _np64(x, shape):
    """float64 C-contiguous numpy copy (or view) of a tensor.  Converted in numpy: torch's
    multi-threaded dtype conversion is much slower on small, busy machines."""
    x = x.detach()
    if x.device.type != "cpu":
        x = x.cpu()
    try:
        a = x.numpy()
    except (TypeError, RuntimeError):  # dtypes numpy lacks (bfloat16...)
        a = x.to(torch.float64).numpy()
    return np.ascontiguousarray(a.reshape(shape), dtype=np.float64)


_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64, torch.float16: np.float16}


def _to_torch(a, dtype, device):
    npd = _NP_DTYPES.get(dtype)
    if npd is not None:
        t = torch.from_numpy(np.ascontiguousarray(a, dtype=npd))
    else:
        t = torch.from_numpy(np.ascontiguousarray(a)).to(dtype)
    return t if device.type == "cpu" else t.to(device)


@njit(cache=True)
def _radix_depth_order(d):
    """Stable argsort of float64 values ascending, NaN last: LSD radix sort, 8-bit digits, on an
    order-preserving integer image of the IEEE bits (-0.0 taken as +0.0, every NaN as the largest
    key). Digit passes where all keys agree are skipped (float32 depths held in float64 leave the
    low 29 bits zero, and the depths of one view share most exponent bits), so it is usually a
    few passes of O(n)."""
    n = d.shape[0]
    dd = d + 0.0  # -0.0 -> +0.0
    bits = dd.view(np.uint64)
    keys = np.empty(n, np.uint64)
    top = np.uint64(1) << np.uint64(63)
    for i in range(n):
        if d[i] != d[i]:
            keys[i] = ~np.uint64(0)
        else:
            b = bits[i]
            keys[i] = ~b if b & top else b | top
    order = np.arange(n)
    k2 = np.empty(n, np.uint64)
    o2 = np.empty(n, np.int64)
    count = np.zeros((8, 257), np.int64)
    for i in range(n):  # all eight digit histograms in one pass
        kk = keys[i]
        for p in range(8):
            count[p, ((kk >> np.uint64(8 * p)) & np.uint64(255)) + 1] += 1
    for p in range(8):
        if count[p, 1:].max() == n:  # every key has the same digit here: nothing would move
            continue
        c = count[p]
        for j in range(256):
            c[j + 1] += c[j]
        sh = np.uint64(8 * p)
        for i in range(n):
            kk = keys[i]
            dgt = (kk >> sh) & np.uint64(255)
            e = c[dgt]
            k2[e] = kk
            o2[e] = order[i]
            c[dgt] = e + 1
        keys, k2 = k2, keys
        order, o2 = o2, order
    return order


# below this many depths numpy's argsort is as fast (and needs no compiled code)
RADIX_MIN = 4096


def depth_order(depths):
    """Front-to-back order: argsort of depth ascending, ties broken by index (= a stable sort),
    NaN depths last.

    From RADIX_MIN depths up, a stable radix sort in numba (the same order, several times faster
    than numpy's sorts). Below, when the depths are float32 values (also float32 values held in
    float64), (depth, index) is packed into one unique int64 key, so numpy's fast unstable sort
    gives the stable order."""
    d = np.asarray(depths)
    n = d.shape[0]
    if n < 2:
        return np.arange(n, dtype=np.int64)
    if n >= RADIX_MIN and d.dtype in (np.float32, np.float64):
        return _radix_depth_order(np.ascontiguousarray(d, dtype=np.float64))
    with np.errstate(over="ignore", invalid="ignore"):
        d32 = d.astype(np.float32)
    if d.dtype == np.float32 or np.array_equal(d32, d, equal_nan=True):
        d32 = d32 + np.float32(0.0)  # -0.0 -> +0.0
        bits = d32.view(np.int32).astype(np.int64)
        bits = np.where(bits < 0, bits ^ 0x7FFFFFFF, bits)  # order-preserving for negatives
        bits = np.where(np.isnan(d32), np.int64(0x7FFFFFFF), bits)
        return np.argsort((bits << 32) | np.arange(n, dtype=np.int64))
    return np.argsort(d, kind="stable").astype(np.int64)


def _prepare(means2d, conics, colors, opacities, depths, radii):
    n = means2d.shape[0]
    dp = _np64(depths, (n,))
    order = depth_order(dp)
    P = _pack_kernel(_np64(means2d, (n, 2)), _np64(conics, (n, 3)), _np64(colors, (n, 3)),
                     _np64(opacities, (n,)), dp, _np64(radii, (n,)), order)
    return order, P


def bin_gaussians(means2d, radii, depths, width, height):
    """Tile binning (for inspection and tests).  Takes tensors; returns a dict with ``order``
    (N,) the depth order, ``offsets`` (n_tiles+1,) and ``ids`` (M,): tile t's Gaussians, front to
    back, are ``order[ids[offsets[t]:offsets[t+1]]]`` (t = ty * tiles_x + tx), and ``tiles_x``,
    ``tiles_y``.

    Gaussians with ``radius <= 0`` (or non-finite mean / radius) are skipped.  A Gaussian takes
    part in tile (tx, ty) iff its footprint ``[mean - radius, mean + radius]^2`` overlaps the
    tile's open square ``(16 tx, 16 (tx+1)) x (16 ty, 16 (ty+1))``.
    """
    n = means2d.shape[0]
    z = torch.ones(n, 3, dtype=torch.float64)
    order, P = _prepare(means2d, z, z, z[:, 0], depths, radii)
    tiles_x = (int(width) + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (int(height) + TILE_SIZE - 1) // TILE_SIZE
    offsets, ids, _, _ = _bin_kernel(P, tiles_x, tiles_y, TILE_SIZE, _N_CHUNKS)
    return dict(order=order, offsets=offsets, ids=ids, tiles_x=tiles_x, tiles_y=tiles_y)


def tile_lists(means2d, radii, width, height, depths=None):
    """Per-tile Gaussian lists in torch_backend.bin_gaussians' format, from the numba binning.

    Returns (ids (I,) int64, offsets (n_tiles + 1,) int64) as tensors: tile t owns the input
    indices ids[offsets[t]:offsets[t+1]], front to back (stable in depth; in index order when
    `depths` is None).  The same lists as torch_backend.bin_gaussians (the same tile rule, see
    :func:`composite`), at a fraction of the cost: the forward-mode compositor (jvp.py) bins
    every view of every refinement step."""
    n = means2d.shape[0]
    if depths is None:
        depths = torch.zeros(n, dtype=torch.float64)
    tiles_x = (int(width) + TILE_SIZE - 1) // TILE_SIZE
    tiles_y = (int(height) + TILE_SIZE - 1) // TILE_SIZE
    with _threads_for(4 * n):
        z = np.ones((n, 3))
        order, P = _prepare(means2d, torch.from_numpy(z), torch.from_numpy(z), torch.from_numpy(z[:, 0]), depths,
                            radii)
        offsets, ids, _, _ = _bin_kernel(P, tiles_x, tiles_y, TILE_SIZE, _N_CHUNKS)
    return torch.from_numpy(order[ids]), torch.from_numpy(offsets)


def _tile_order(n_tiles):
    """Tiles in a scattered order (t = i * stride mod n_tiles, stride ~ 0.618 n_tiles and coprime
    with it), so that the contiguous blocks of iterations numba hands to each thread cover the
    whole image rather than bands of it (better balance when the scene is uneven)."""
    if n_tiles <= 2:
        return np.arange(n_tiles, dtype=np.int64)
    stride = max(1, int(round(0.6180339887 * n_tiles)))
    while math.gcd(stride, n_tiles) != 1:
        stride += 1
    return (np.arange(n_tiles, dtype=np.int64) * stride) % n_tiles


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
        if width < 0 or height < 0:
            raise ValueError(f"image size must be non-negative, got {width}x{height}")
        tdtype = _float_dtype(means2d, conics, colors, opacities, depths, background)
        device = means2d.device
        n = means2d.shape[0]
        bg = np.zeros(3) if background is None else _np64(background, (3,))
        tiles_x = (width + TILE_SIZE - 1) // TILE_SIZE
        tiles_y = (height + TILE_SIZE - 1) // TILE_SIZE
        rgb = np.empty((height, width, 3))
        dep = np.empty((height, width))
        tf = np.empty((height, width))
        last = np.empty((height, width), np.int32)
        with _threads_for(4 * n + width * height):
            order, P = _prepare(means2d, conics, colors, opacities, depths, radii)
            offsets, ids, slot, goff = _bin_kernel(P, tiles_x, tiles_y, TILE_SIZE, _N_CHUNKS)
            tile_order = _tile_order(tiles_x * tiles_y)
            if width > 0 and height > 0:
                _forward_kernel(P, bg, offsets, ids, tile_order, width, height, tiles_x,
                                TILE_SIZE, rgb, dep, tf, last)

        ctx.saved = (P, bg, order, offsets, ids, slot, goff, tile_order, tf, last, width, height,
                     tiles_x, tiles_y)
        ctx.has_bg = background is not None
        ctx.in_meta = tuple((x.dtype, x.shape) for x in (means2d, conics, colors, opacities, depths))
        ctx.bg_dtype = background.dtype if background is not None else None
        ctx.device = device
        return tuple(_to_torch(a, tdtype, device) for a in (rgb, dep, 1.0 - tf))

    @staticmethod
    def backward(ctx, g_rgb, g_depth, g_alpha):
        (P, bg, order, offsets, ids, slot, goff, tile_order, tf, last, width, height,
         tiles_x, tiles_y) = ctx.saved
        n = P.shape[0]
        needs = ctx.needs_input_grad

        def prep(g, shape):
            return np.zeros(shape) if g is None else _np64(g, shape)

        grb = prep(g_rgb, (height, width, 3))
        gdp = prep(g_depth, (height, width))
        gal = prep(g_alpha, (height, width))

        M = ids.shape[0]
        if M > 0 and width > 0 and height > 0 and any(needs[:5]):
            entry = np.zeros((M, 10))
            with _threads_for(M + width * height):
                _backward_kernel(P, bg, offsets, ids, slot, tile_order, width, height, tiles_x,
                                 TILE_SIZE, tf, last, grb, gdp, gal, entry)
                per = _scatter_kernel(entry, goff, order)
            del entry
        else:
            per = np.zeros((n, 10))

        def out(sl, idx):
            if not needs[idx]:
                return None
            dtype, shape = ctx.in_meta[idx]
            return _to_torch(per[:, sl], dtype, ctx.device).reshape(shape)

        grads = [out(slice(0, 2), 0), out(slice(2, 5), 1), out(slice(5, 8), 2),
                 out(slice(8, 9), 3), out(slice(9, 10), 4)]
        gbg = None
        if ctx.has_bg and needs[8]:
            gbg = np.einsum("ij,ijc->c", tf, grb)
            gbg = _to_torch(gbg, ctx.bg_dtype, ctx.device)
        return (*grads, None, None, None, gbg)


def composite(means2d, conics, colors, opacities, depths, radii, width, height, background=None):
    """Alpha-composite projected 2D Gaussians front to back (numba CPU backend).

    means2d (N,2) pixel coords (pixel (row i, col j) has centre (j+0.5, i+0.5));
    conics (N,3) = (a, b, c) of the inverse 2D covariance [[a, b], [b, c]];
    colors (N,3); opacities (N,) in [0,1]; depths (N,) camera z > 0 (sorting key, front to back,
    ties by index, and the depth output); radii (N,) pixel radius of the square footprint,
    <= 0 means culled. background (3,) or None (= black).

    Returns rgb (H,W,3), depth (H,W) = sum_i T_i alpha_i z_i (not normalised by alpha) and
    alpha (H,W) = 1 - T_final, in float64 if any float input is float64, else float32.
    Differentiable w.r.t. means2d, conics, colors, opacities, depths and background.

    Per pixel (gsplat / INRIA 3DGS rules): sigma = 0.5*(a dx^2 + c dy^2) + b dx dy with
    d = pixel_centre - mean; skip if sigma < 0; alpha = min(0.99, opacity*exp(-sigma)); skip if
    alpha < 1/255; stop (without compositing it) at the first Gaussian with T*(1-alpha) <= 1e-4.
    A Gaussian takes part in a 16x16 tile iff its footprint [mean-radius, mean+radius]^2 overlaps
    the tile (open squares: a footprint that only touches a tile's edge does not count).
    """
    return CompositeFunction.apply(means2d, conics, colors, opacities, depths, radii,
                                   int(width), int(height), background)


_WARM = []


def warmup():
    """Compile the kernels (or load them from numba's on-disk cache) with a tiny call."""
    if _WARM:
        return
    g = torch.Generator().manual_seed(0)
    n = 4
    means = (torch.rand(n, 2, generator=g) * 20).requires_grad_(True)
    conics = torch.tensor([[0.3, 0.0, 0.3]]).repeat(n, 1).requires_grad_(True)
    colors = torch.rand(n, 3, generator=g).requires_grad_(True)
    op = torch.full((n,), 0.5).requires_grad_(True)
    z = (torch.rand(n, generator=g) + 1).requires_grad_(True)
    r = torch.full((n,), 5.0)
    bg = torch.zeros(3, requires_grad=True)
    rgb, d, a = composite(means, conics, colors, op, z, r, 20, 18, bg)
    (rgb.sum() + d.sum() + a.sum()).backward()
    _WARM.append(True)
