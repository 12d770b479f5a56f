"""Pure-torch alpha compositing (autograd for the backward pass).

`composite_tiled` is the straightforward tile-binned CPU compositor; `composite_dense` evaluates every
Gaussian at every pixel and is the reference the faster backends are tested against. Both follow the
3DGS rules: front-to-back order by depth, alpha = min(0.99, o * exp(-sigma)), Gaussians with
alpha < 1/255 skipped, and compositing stops before the Gaussian that would bring the transmittance
to 1e-4 or below.
"""

from __future__ import annotations

import torch

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
T_MIN = 1e-4


def _alphas(pix: torch.Tensor, means2d, conics, opacities) -> torch.Tensor:
    """(P, 2) pixel centres x (M,) Gaussians -> (P, M) alphas with the skip rules applied."""
    d = pix[:, None, :] - means2d[None, :, :]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = conics[:, 0], conics[:, 1], conics[:, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    valid = sigma >= 0  # False for NaN too
    # exp of the masked sigma: with an indefinite conic sigma can be << 0, exp(-sigma) overflows
    # (float32 already at sigma < -88) and torch.where's backward would give 0 * inf = NaN
    sigma_safe = torch.where(valid, sigma, torch.zeros_like(sigma))
    alpha = torch.clamp_max(opacities[None, :] * torch.exp(-sigma_safe), ALPHA_MAX)
    keep = valid & (alpha >= ALPHA_MIN)
    return torch.where(keep, alpha, torch.zeros_like(alpha))


def _blend(alpha: torch.Tensor, T_run: torch.Tensor, T: torch.Tensor):
    """Front-to-back blending weights of a (P, M) alpha block.

    T_run is the product of (1 - alpha) over *all* earlier Gaussians and decides the stop (once it
    falls to T_MIN nothing more is composited, in this block or later ones); T is the transmittance
    over the Gaussians actually composited. Returns (weights, T_run, T) after the block.
    """
    one_minus = 1.0 - alpha
    excl = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), one_minus[:, :-1]], dim=1), dim=1)
    T_before = T_run[:, None] * excl
    include = (T_before * one_minus) > T_MIN
    w = torch.where(include, T_before * alpha, torch.zeros_like(alpha))
    T = T * torch.where(include, one_minus, torch.ones_like(one_minus)).prod(dim=1)
    return w, T_run * one_minus.prod(dim=1), T


def _pixel_centres(x0, y0, x1, y1, dtype):
    ys, xs = torch.meshgrid(torch.arange(y0, y1, dtype=dtype), torch.arange(x0, x1, dtype=dtype), indexing="ij")
    return torch.stack([xs.reshape(-1) + 0.5, ys.reshape(-1) + 0.5], dim=1)


def _background(background, dtype):
    return torch.zeros(3, dtype=dtype) if background is None else torch.as_tensor(background, dtype=dtype)


def _tile_rects(means2d, radii, width, height, tile=TILE):
    """Half-open tile ranges [tx0, tx1) x [ty0, ty1) of the tiles each Gaussian takes part in.

    The rule is numba_backend's: a Gaussian takes part in tile (tx, ty) iff its square footprint
    [mean - radius, mean + radius]^2 overlaps the tile's open square
    (tile tx, tile (tx+1)) x (tile ty, tile (ty+1)), i.e. mx - r < tile (tx+1) and mx + r > tile tx
    (a footprint that only touches a tile's edge does not count; one wholly outside the image's
    tiles takes part nowhere: tiles are not clamped into the image). Gaussians with radius <= 0 or a non-finite mean or radius take part nowhere.
    Computed in float64 whatever the input dtype, as numba does, so both bin identically.
    Empty ranges come back as tx1 == tx0 (and ty1 == ty0).
    """
    tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
    m, r = means2d.detach().to(torch.float64), radii.detach().to(torch.float64)
    ok = (r > 0) & torch.isfinite(r) & torch.isfinite(m).all(dim=1)
    mx = torch.where(ok, m[:, 0], torch.zeros_like(r))
    my = torch.where(ok, m[:, 1], torch.zeros_like(r))
    rr = torch.where(ok, r, torch.zeros_like(r))

    def clamp(v, hi):  # clamp as floats first: no overflow converting huge values to int64
        return torch.clamp(v, 0.0, float(hi)).long()

    tx0, tx1 = clamp(torch.floor((mx - rr) / tile), tw), clamp(torch.ceil((mx + rr) / tile), tw)
    ty0, ty1 = clamp(torch.floor((my - rr) / tile), th), clamp(torch.ceil((my + rr) / tile), th)
    empty = ~ok | (tx1 <= tx0) | (ty1 <= ty0)
    tx1 = torch.where(empty, tx0, tx1)
    ty1 = torch.where(empty, ty0, ty1)
    return tx0, tx1, ty0, ty1


def composite_dense(means2d, conics, colors, opacities, depths, radii, width, height, background=None):
    """Reference compositor: every live Gaussian at every pixel of the tiles its footprint touches
    (the same tile rule as the binned compositors, so all backends give the same image). Small
    images only."""
    dtype = means2d.dtype
    live = torch.nonzero(radii > 0).squeeze(1)
    order = live[torch.argsort(depths[live].detach(), stable=True)]
    pix = _pixel_centres(0, 0, width, height, dtype)
    alpha = _alphas(pix, means2d[order], conics[order], opacities[order])
    tx0, tx1, ty0, ty1 = _tile_rects(means2d[order], radii[order], width, height)
    ptx, pty = (pix[:, 0].floor().long() // TILE)[:, None], (pix[:, 1].floor().long() // TILE)[:, None]
    in_tile = (ptx >= tx0[None]) & (ptx < tx1[None]) & (pty >= ty0[None]) & (pty < ty1[None])
    alpha = torch.where(in_tile, alpha, torch.zeros_like(alpha))
    ones = torch.ones(pix.shape[0], dtype=dtype)
    w, _, T = _blend(alpha, ones, ones)
    bg = _background(background, dtype)
    rgb = w @ colors[order] + T[:, None] * bg
    depth = w @ depths[order]
    return rgb.reshape(height, width, 3), depth.reshape(height, width), (1 - T).reshape(height, width)


def bin_gaussians(means2d, radii, width, height, tile=TILE, depths=None):
    """Tile binning: for each tile, the Gaussians that take part in it (see `_tile_rects`; the same
    rule as numba_backend), sorted by depth.

    Returns (gaussian_ids (I,), tile_offsets (n_tiles + 1,)) so tile k owns ids[offsets[k]:offsets[k+1]].
    """
    with torch.no_grad():
        tw, th = (width + tile - 1) // tile, (height + tile - 1) // tile
        live = torch.nonzero(radii > 0).squeeze(1)
        if depths is not None:
            live = live[torch.argsort(depths[live].detach(), stable=True)]
        tx0, tx1, ty0, ty1 = _tile_rects(means2d[live], radii[live], width, height, tile)
        nx, ny = tx1 - tx0, ty1 - ty0
        counts = nx * ny
        owner = torch.repeat_interleave(torch.arange(live.shape[0]), counts)
        start = torch.cumsum(counts, 0) - counts
        local = torch.arange(owner.shape[0]) - start[owner]
        tiles = (ty0[owner] + local // nx[owner]) * tw + tx0[owner] + local % nx[owner]
        order = torch.argsort(tiles, stable=True)  # stable: keeps depth order inside each tile
        ids = live[owner[order]]
        offsets = torch.zeros(tw * th + 1, dtype=torch.long)
        offsets[1:] = torch.cumsum(torch.bincount(tiles, minlength=tw * th), 0)
        return ids, offsets


def composite_tiled(means2d, conics, colors, opacities, depths, radii, width, height, background=None,
                    chunk: int = 512):
    """Tile-binned compositor: 16x16 tiles, depth chunks, early stop once a tile is opaque."""
    dtype = means2d.dtype
    tw, th = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    ids, offsets = bin_gaussians(means2d, radii, width, height, depths=depths)
    bg = _background(background, dtype)
    tiles_rgb, tiles_depth, tiles_alpha = [], [], []
    for ty in range(th):
        for tx in range(tw):
            x0, y0 = tx * TILE, ty * TILE
            x1, y1 = min(x0 + TILE, width), min(y0 + TILE, height)
            pix = _pixel_centres(x0, y0, x1, y1, dtype)
            P = pix.shape[0]
            T = torch.ones(P, dtype=dtype)
            T_run = T
            rgb = torch.zeros(P, 3, dtype=dtype)
            dep = torch.zeros(P, dtype=dtype)
            k = ty * tw + tx
            tile_ids = ids[offsets[k]:offsets[k + 1]]
            for c0 in range(0, tile_ids.shape[0], chunk):
                g = tile_ids[c0:c0 + chunk]
                alpha = _alphas(pix, means2d[g], conics[g], opacities[g])
                w, T_run, T = _blend(alpha, T_run, T)
                rgb = rgb + w @ colors[g]
                dep = dep + w @ depths[g]
                if bool((T_run <= T_MIN).all()):
                    break
            rgb = rgb + T[:, None] * bg
            tiles_rgb.append(rgb.reshape(y1 - y0, x1 - x0, 3))
            tiles_depth.append(dep.reshape(y1 - y0, x1 - x0))
            tiles_alpha.append((1 - T).reshape(y1 - y0, x1 - x0))
    rows = lambda tiles: torch.cat([torch.cat(tiles[r * tw:(r + 1) * tw], dim=1) for r in range(th)], dim=0)  # noqa: E731
    return rows(tiles_rgb), rows(tiles_depth), rows(tiles_alpha)
