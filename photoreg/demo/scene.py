"""A procedural, textured room made of Gaussians, and camera trajectories inside it.

Everything here is deterministic given a seed (numpy ``Generator`` only, no global RNG).

* :func:`make_room` builds the ground-truth scene: an 8 x 6 x 3 room (floor at z = 0, world up = +z,
  centred on the z axis), four walls, no ceiling, and a handful of objects (boxes, a shelf, spheres,
  cylinders, a table with things on it). Every surface is tiled with flat Gaussians whose thin axis
  (local z, ``log_scales[:, 2]``) is the surface normal and whose in-plane size overlaps the
  neighbours, so renders look like continuous surfaces. Colours come from a per-surface random
  texture: multi-octave value noise, random sinusoids, blobs and framed "posters" -- rich and not
  periodic, so SIFT matches between views are unambiguous.
* :func:`make_trajectories` puts two camera arcs (and held-out test views) on an ellipse around the
  room centre, looking outward and slightly down, with the arcs' offset solved so that the visible-set IoU
  (:func:`overlap_fraction`) hits the requested overlap.
* :func:`make_partial_model` imitates what a 3DGS trainer would give from a set of cameras.
* :func:`random_sim3` draws a random similarity transform.

Visibility (:func:`visible_mask`) is frustum + in front of the camera, tested on the Gaussians'
means only; occlusion is *not* modelled (a wall behind a box counts as seen).
"""

from __future__ import annotations

import math
import zlib

import numpy as np
import torch

from photoreg.camera import Camera
from photoreg.model import GaussianModel, num_sh_coeffs

C0 = 0.28209479177387814  # degree-0 SH constant: colour = C0 * dc + 0.5
C1 = 0.4886025119029199  # degree-1 SH constant

ROOM_SIZE = (8.0, 6.0, 3.0)  # x, y, z extents; floor at z = 0, walls at x = +-4, y = +-3
DEFAULT_EXTENT = float(np.linalg.norm(ROOM_SIZE))  # bounding-box diagonal of the room, ~10.44
CAMERA_HEIGHT = 1.5
CAMERA_RADII = (1.8, 1.2)  # semi-axes (x, y) of the ellipse the cameras fly on
_SIGMA = 0.7  # in-plane sigma / sample spacing: neighbours overlap, no seams
_KEEP_OUT = (CAMERA_RADII[0] + 0.6, CAMERA_RADII[1] + 0.6)  # objects stay outside this ellipse

__all__ = [
    "make_room",
    "make_trajectories",
    "make_partial_model",
    "random_sim3",
    "visible_mask",
    "overlap_fraction",
    "DEFAULT_EXTENT",
    "ROOM_SIZE",
]


# ----------------------------------------------------------------------------------------------
# small geometry helpers
# ----------------------------------------------------------------------------------------------
def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), w x y z, w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    # Four candidate |components| (Shepperd); pick the largest for stability.
    cand = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=1
    )
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(k)), k], 1e-300))
    r = R
    # k == 0: w largest
    i = k == 0
    q[i, 0] = 0.25 * s[i]
    q[i, 1] = (r[i, 2, 1] - r[i, 1, 2]) / s[i]
    q[i, 2] = (r[i, 0, 2] - r[i, 2, 0]) / s[i]
    q[i, 3] = (r[i, 1, 0] - r[i, 0, 1]) / s[i]
    i = k == 1
    q[i, 0] = (r[i, 2, 1] - r[i, 1, 2]) / s[i]
    q[i, 1] = 0.25 * s[i]
    q[i, 2] = (r[i, 0, 1] + r[i, 1, 0]) / s[i]
    q[i, 3] = (r[i, 0, 2] + r[i, 2, 0]) / s[i]
    i = k == 2
    q[i, 0] = (r[i, 0, 2] - r[i, 2, 0]) / s[i]
    q[i, 1] = (r[i, 0, 1] + r[i, 1, 0]) / s[i]
    q[i, 2] = 0.25 * s[i]
    q[i, 3] = (r[i, 1, 2] + r[i, 2, 1]) / s[i]
    i = k == 3
    q[i, 0] = (r[i, 1, 0] - r[i, 0, 1]) / s[i]
    q[i, 1] = (r[i, 0, 2] + r[i, 2, 0]) / s[i]
    q[i, 2] = (r[i, 1, 2] + r[i, 2, 1]) / s[i]
    q[i, 3] = 0.25 * s[i]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q = _normalize(q)
    return q.reshape(*shape, 4)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = _normalize(np.asarray(q, dtype=np.float64))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _frame_from_normal(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (t1, t2) with t1 x t2 = n, for unit normals n (M, 3)."""
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    t1 = _normalize(np.cross(ref, n))
    t2 = np.cross(n, t1)
    return t1, t2


# ----------------------------------------------------------------------------------------------
# textures
# ----------------------------------------------------------------------------------------------
class _Texture:
    """A random, non-periodic RGB texture over a (u, v) domain measured in metres."""

    def __init__(self, rng: np.random.Generator, size_u: float, size_v: float, busy: float = 1.0):
        self.size = (float(size_u), float(size_v))
        area = max(size_u * size_v, 1e-3)
        self.base = rng.uniform(0.2, 0.8, 3)
        # Value-noise octaves: (cell size, rgb mixing matrix, lattice values)
        self.octaves = []
        for cell, amp in ((1.1, 0.16), (0.4, 0.14), (0.14, 0.07)):
            gu = int(math.ceil(size_u / cell)) + 3
            gv = int(math.ceil(size_v / cell)) + 3
            lattice = rng.standard_normal((gu, gv, 2))
            mix = rng.normal(0.0, amp, (2, 3))
            self.octaves.append((cell, mix, lattice))
        # A few random plane waves (incommensurate frequencies -> not periodic overall)
        k = 3
        ang = rng.uniform(0, 2 * np.pi, k)
        freq = rng.uniform(0.4, 3.0, k) * 2 * np.pi
        self.waves = (
            np.stack([np.cos(ang), np.sin(ang)], 1) * freq[:, None],
            rng.uniform(0, 2 * np.pi, k),
            rng.normal(0.0, 0.04, (k, 3)),
        )
        # Blobs: discs and rings with sharp edges
        n_blobs = int(rng.poisson(4.0 * busy * area)) + 2
        self.blobs = []
        for _ in range(n_blobs):
            c = rng.uniform(0, 1, 2) * self.size
            r = float(np.exp(rng.uniform(np.log(0.06), np.log(0.25))))
            ring = rng.random() < 0.3
            self.blobs.append((c, r, ring, rng.uniform(0.25 * r, 0.6 * r), rng.uniform(0.0, 1.0, 3)))
        # Posters: framed rectangles with their own content
        n_posters = int(rng.poisson(0.45 * busy * area)) + (1 if area > 0.5 else 0)
        self.posters = []
        for _ in range(n_posters):
            w = float(rng.uniform(0.3, 0.8) * min(size_u, 1.6))
            h = float(rng.uniform(0.3, 0.8) * min(size_v, 1.6))
            u0 = float(rng.uniform(-0.1 * w, max(size_u - 0.9 * w, 0.0)))
            v0 = float(rng.uniform(-0.1 * h, max(size_v - 0.9 * h, 0.0)))
            kind = int(rng.integers(0, 4))
            frame = float(rng.uniform(0.02, 0.06))
            self.posters.append(
                dict(
                    box=(u0, v0, w, h),
                    kind=kind,
                    frame=frame,
                    frame_col=rng.uniform(0.0, 1.0, 3) * (0.25 if rng.random() < 0.5 else 1.0),
                    col_a=rng.uniform(0.0, 1.0, 3),
                    col_b=rng.uniform(0.0, 1.0, 3),
                    ang=float(rng.uniform(0, np.pi)),
                    period=float(rng.uniform(0.12, 0.35)),
                    centre=rng.uniform(0.2, 0.8, 2),
                    lattice=rng.standard_normal((8, 8)),
                )
            )

    @staticmethod
    def _value_noise(lattice: np.ndarray, cell: float, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        fu = u / cell + 1.0
        fv = v / cell + 1.0
        gu, gv = lattice.shape[:2]
        iu = np.clip(np.floor(fu).astype(np.int64), 0, gu - 2)
        iv = np.clip(np.floor(fv).astype(np.int64), 0, gv - 2)
        a = np.clip(fu - iu, 0.0, 1.0)
        b = np.clip(fv - iv, 0.0, 1.0)
        a = a * a * (3 - 2 * a)
        b = b * b * (3 - 2 * b)
        if lattice.ndim == 3:
            a = a[:, None]
            b = b[:, None]
        l00 = lattice[iu, iv]
        l10 = lattice[iu + 1, iv]
        l01 = lattice[iu, iv + 1]
        l11 = lattice[iu + 1, iv + 1]
        return (l00 * (1 - a) + l10 * a) * (1 - b) + (l01 * (1 - a) + l11 * a) * b

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        u, v = uv[:, 0], uv[:, 1]
        col = np.broadcast_to(self.base, (len(u), 3)).copy()
        for cell, mix, lattice in self.octaves:
            col += self._value_noise(lattice, cell, u, v) @ mix
        kvec, phase, amp = self.waves
        col += np.sin(uv @ kvec.T + phase) @ amp
        # Blobs and posters only touch points in a u-range: find those by binary search.
        order = np.argsort(u, kind="stable")
        us = u[order]

        def near_u(lo, hi):
            i0, i1 = np.searchsorted(us, [lo, hi])
            return order[i0:i1]

        for c, r, ring, width, bcol in self.blobs:
            idx = near_u(c[0] - r - width, c[0] + r + width)
            d = np.hypot(u[idx] - c[0], v[idx] - c[1])
            m = (np.abs(d - r) < 0.5 * width) if ring else (d < r)
            col[idx[m]] = bcol
        for p in self.posters:
            u0, v0, w, h = p["box"]
            idx = near_u(u0, u0 + w)
            lu, lv = u[idx] - u0, v[idx] - v0
            inside = (lu >= 0) & (lu <= w) & (lv >= 0) & (lv <= h)
            if not inside.any():
                continue
            lu, lv = lu[inside], lv[inside]
            inside = idx[inside]
            f = p["frame"]
            frame = (lu < f) | (lu > w - f) | (lv < f) | (lv > h - f)
            kind = p["kind"]
            if kind == 0:  # stripes at a random angle, period changing across the poster
                s = lu * math.cos(p["ang"]) + lv * math.sin(p["ang"])
                t = np.sin(2 * np.pi * s / (p["period"] * (1 + 0.6 * lv / max(h, 1e-6))))
            elif kind == 1:  # concentric rings around an off-centre point
                d = np.hypot(lu - p["centre"][0] * w, lv - p["centre"][1] * h)
                t = np.sin(2 * np.pi * d / p["period"])
            elif kind == 2:  # two-tone blotches (value noise thresholded)
                t = self._value_noise(p["lattice"], max(w, h) / 5.0, lu, lv)
            else:  # diagonal split plus a disc
                d = np.hypot(lu - p["centre"][0] * w, lv - p["centre"][1] * h)
                t = np.where((lu / w + lv / h > 1.0) ^ (d < 0.25 * min(w, h)), 1.0, -1.0)
            inner = np.where((t > 0)[:, None], p["col_a"], p["col_b"])
            inner[frame] = p["frame_col"]
            col[inside] = inner
        return np.clip(col, 0.02, 0.98)


# ----------------------------------------------------------------------------------------------
# surfaces -> Gaussians
# ----------------------------------------------------------------------------------------------
class _Surfaces:
    """Accumulates surface samples: means, tangent frames, in-plane sigmas, colours, labels."""

    def __init__(self, rng: np.random.Generator, spacing: float, sh_k: int,
                 sh_rng: np.random.Generator):
        self.rng = rng
        self.sh_rng = sh_rng  # separate stream: geometry and colours do not depend on sh_degree
        self.spacing = spacing
        self.sh_k = sh_k
        self.parts: list[dict] = []
        self.label_names: list[str] = []

    def _label(self, name: str) -> int:
        if name not in self.label_names:
            self.label_names.append(name)
        return self.label_names.index(name)

    def _add(self, label, means, t1, t2, s1, s2, uv, texture):
        self.parts.append(
            dict(label=self._label(label), means=means, t1=t1, t2=t2, s1=s1, s2=s2,
                 rgb=texture(uv), view=self.sh_rng.normal(0.0, 0.06, (15, 3))[: self.sh_k - 1])
        )

    def plane(self, label, origin, eu, ev, wu, wv, texture=None, count=None):
        """Rectangle origin + [0, wu] eu + [0, wv] ev on a jittered grid."""
        rng, s = self.rng, self.spacing
        eu = _normalize(np.asarray(eu, float))
        ev = _normalize(np.asarray(ev, float))
        if count is None:
            nu, nv = max(1, round(wu / s)), max(1, round(wv / s))
        else:  # exactly `count` points: a grid just large enough, random extras removed
            nu = max(1, round(math.sqrt(count * wu / wv)))
            nv = max(1, math.ceil(count / nu))
        gu, gv = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        gu = gu.ravel() + 0.5 + rng.uniform(-0.2, 0.2, gu.size)
        gv = gv.ravel() + 0.5 + rng.uniform(-0.2, 0.2, gv.size)
        if count is not None and gu.size > count:
            keep = np.sort(rng.permutation(gu.size)[:count])
            gu, gv = gu[keep], gv[keep]
        uv = np.stack([gu * wu / nu, gv * wv / nv], 1)
        means = np.asarray(origin, float) + uv[:, :1] * eu + uv[:, 1:] * ev
        m = len(means)
        texture = texture or _Texture(rng, wu, wv)
        self._add(label, means, np.tile(eu, (m, 1)), np.tile(ev, (m, 1)),
                  np.full(m, _SIGMA * wu / nu), np.full(m, _SIGMA * wv / nv), uv, texture)

    def box(self, label, centre_xy, size, yaw, z0=0.0, bottom=False):
        """An upright box (w, d, h) standing at height z0, rotated by `yaw` about z."""
        w, d, h = size
        c, s_ = math.cos(yaw), math.sin(yaw)
        ex = np.array([c, s_, 0.0])
        ey = np.array([-s_, c, 0.0])
        ez = np.array([0.0, 0.0, 1.0])
        o = np.array([centre_xy[0], centre_xy[1], z0]) - 0.5 * w * ex - 0.5 * d * ey
        faces = [
            (o, ex, ez, w, h),  # front (-y side)
            (o + d * ey + w * ex, -ex, ez, w, h),  # back
            (o + w * ex, ey, ez, d, h),  # right
            (o + d * ey, -ey, ez, d, h),  # left
            (o + h * ez, ex, ey, w, d),  # top
        ]
        if bottom:
            faces.append((o + d * ey, ex, -ey, w, d))
        for org, eu, ev, wu, wv in faces:
            self.plane(label, org, eu, ev, wu, wv)

    def sphere(self, label, centre, radius):
        rng = self.rng
        area = 4 * np.pi * radius**2
        n = max(12, round(area / self.spacing**2))
        i = np.arange(n) + 0.5 + rng.uniform(-0.2, 0.2, n)
        i = np.clip(i, 0.01, n - 0.01)
        cz = 1 - 2 * i / n
        phi = np.pi * (1 + 5**0.5) * np.arange(n) + rng.uniform(-0.1, 0.1, n)
        rxy = np.sqrt(np.maximum(1 - cz**2, 0))
        nrm = np.stack([rxy * np.cos(phi), rxy * np.sin(phi), cz], 1)
        t1, t2 = _frame_from_normal(nrm)
        sig = _SIGMA * math.sqrt(area / n)
        uv = np.stack([radius * (np.mod(phi, 2 * np.pi)), radius * np.arccos(np.clip(cz, -1, 1))], 1)
        tex = _Texture(rng, 2 * np.pi * radius, np.pi * radius, busy=3.0)
        self._add(label, np.asarray(centre, float) + radius * nrm, t1, t2,
                  np.full(n, sig), np.full(n, sig), uv, tex)

    def cylinder(self, label, centre_xy, radius, height, z0=0.0, top=True):
        rng, s = self.rng, self.spacing
        circ = 2 * np.pi * radius
        nu, nv = max(3, round(circ / s)), max(1, round(height / s))
        gu, gv = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
        gu = gu.ravel() + 0.5 + rng.uniform(-0.2, 0.2, gu.size)
        gv = gv.ravel() + 0.5 + rng.uniform(-0.2, 0.2, gv.size)
        phi = 2 * np.pi * gu / nu
        z = z0 + gv * height / nv
        m = len(phi)
        radial = np.stack([np.cos(phi), np.sin(phi), np.zeros(m)], 1)
        means = np.array([centre_xy[0], centre_xy[1], 0.0]) + radius * radial
        means[:, 2] = z
        t1 = np.stack([-np.sin(phi), np.cos(phi), np.zeros(m)], 1)
        t2 = np.tile([0.0, 0.0, 1.0], (m, 1))
        uv = np.stack([radius * phi, z - z0], 1)
        self._add(label, means, t1, t2, np.full(m, _SIGMA * circ / nu), np.full(m, _SIGMA * height / nv),
                  uv, _Texture(rng, circ, height, busy=2.0))
        if top:
            self.disk(label, (centre_xy[0], centre_xy[1], z0 + height), radius)

    def disk(self, label, centre, radius):
        rng = self.rng
        area = np.pi * radius**2
        n = max(4, round(area / self.spacing**2))
        i = np.arange(n) + 0.5
        r = radius * np.sqrt(i / n) * rng.uniform(0.97, 1.0, n)
        th = i * np.pi * (3 - 5**0.5) + rng.uniform(-0.05, 0.05, n)
        uv = np.stack([r * np.cos(th), r * np.sin(th)], 1)
        means = np.asarray(centre, float) + np.concatenate([uv, np.zeros((n, 1))], 1)
        sig = _SIGMA * math.sqrt(area / n)
        tex = _Texture(rng, 2 * radius, 2 * radius, busy=3.0)
        self._add(label, means, np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 1.0, 0], (n, 1)),
                  np.full(n, sig), np.full(n, sig), uv + radius, tex)

    def count(self) -> int:
        return sum(len(p["means"]) for p in self.parts)


def _place_objects(rng: np.random.Generator) -> list[dict]:
    """Random, non-overlapping object layout between the camera ellipse and the walls."""
    hx, hy = ROOM_SIZE[0] / 2, ROOM_SIZE[1] / 2
    placed: list[dict] = []

    def free(xy, rad):
        return all(np.hypot(*(xy - o["xy"])) >= rad + o["rad"] + 0.1 for o in placed)

    # A tall shelf against a randomly chosen wall.
    sw, sd, sh = rng.uniform(0.8, 1.2), rng.uniform(0.3, 0.45), rng.uniform(1.6, 2.1)
    wall = int(rng.integers(0, 4))
    along = rng.uniform(-0.6, 0.6)
    if wall < 2:  # x = -+hx
        sign = -1 if wall == 0 else 1
        xy = np.array([sign * (hx - sd / 2 - 0.02), along * (hy - sw)])
        yaw = np.pi / 2
    else:
        sign = -1 if wall == 2 else 1
        xy = np.array([along * (hx - sw), sign * (hy - sd / 2 - 0.02)])
        yaw = 0.0
    placed.append(dict(kind="shelf", xy=xy, rad=0.5 * math.hypot(sw, sd), size=(sw, sd, sh), yaw=yaw))

    specs = [("table", None)] + [("box", None)] * 3 + [("cylinder", None)] * 2 + [("sphere", None)] * 2
    order = rng.permutation(len(specs))
    az0 = rng.uniform(0, 2 * np.pi)
    for slot, k in enumerate(order):
        kind = specs[k][0]
        if kind == "table":
            size = (rng.uniform(1.0, 1.3), rng.uniform(0.55, 0.75), rng.uniform(0.7, 0.8))
            rad = 0.5 * math.hypot(size[0], size[1])
        elif kind == "box":
            size = (rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.6), rng.uniform(0.3, 1.1))
            rad = 0.5 * math.hypot(size[0], size[1])
        elif kind == "cylinder":
            size = (rng.uniform(0.12, 0.28), rng.uniform(0.4, 1.3))
            rad = size[0]
        else:
            size = (rng.uniform(0.18, 0.35),)
            rad = size[0]
        for attempt in range(200):
            az = az0 + 2 * np.pi * (slot + rng.uniform(0.1, 0.9)) / len(specs) + (attempt // 20) * 0.7
            dirn = np.array([math.cos(az), math.sin(az)])
            lim = []
            if abs(dirn[0]) > 1e-9:
                lim.append((hx - rad - 0.05) / abs(dirn[0]))
            if abs(dirn[1]) > 1e-9:
                lim.append((hy - rad - 0.05) / abs(dirn[1]))
            rmin = 1.0 / math.hypot(dirn[0] / (_KEEP_OUT[0] + rad), dirn[1] / (_KEEP_OUT[1] + rad))
            rmax = min(lim)
            if rmax < rmin:
                continue
            xy = dirn * rng.uniform(rmin, rmax)
            if free(xy, rad):
                placed.append(dict(kind=kind, xy=xy, rad=rad, size=size, yaw=rng.uniform(0, np.pi)))
                break
    return placed


def _build_objects(surf: _Surfaces, objects: list[dict], rng: np.random.Generator) -> None:
    counts: dict[str, int] = {}
    for o in objects:
        kind = o["kind"]
        idx = counts.get(kind, 0)
        counts[kind] = idx + 1
        label = f"{kind}_{idx}" if kind != "shelf" else "shelf"
        xy, yaw, size = o["xy"], o["yaw"], o["size"]
        if kind in ("box", "shelf"):
            surf.box(label, xy, size, yaw)
        elif kind == "cylinder":
            surf.cylinder(label, xy, size[0], size[1])
        elif kind == "sphere":
            surf.sphere(label, (xy[0], xy[1], size[0]), size[0])
        elif kind == "table":
            w, d, h = size
            thick = 0.05
            surf.box(label, xy, (w, d, thick), yaw, z0=h - thick, bottom=True)
            c, s_ = math.cos(yaw), math.sin(yaw)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    lx, ly = sx * (0.5 * w - 0.08), sy * (0.5 * d - 0.08)
                    p = (xy[0] + c * lx - s_ * ly, xy[1] + s_ * lx + c * ly)
                    surf.cylinder(label, p, 0.03, h - thick, top=False)
            # things on the table
            r = rng.uniform(0.08, 0.15)
            lx = rng.uniform(-0.3, 0.0) * w
            p = (xy[0] + c * lx, xy[1] + s_ * lx)
            surf.sphere(label, (p[0], p[1], h + r), r)
            bw, bd, bh = rng.uniform(0.15, 0.3), rng.uniform(0.12, 0.25), rng.uniform(0.1, 0.35)
            lx = rng.uniform(0.1, 0.3) * w
            p = (xy[0] + c * lx, xy[1] + s_ * lx)
            surf.box(label, p, (bw, bd, bh), yaw + rng.uniform(-0.5, 0.5), z0=h)


def make_room(seed: int = 0, n_gaussians: int = 60_000, sh_degree: int = 1
              ) -> tuple[GaussianModel, dict]:
    """A textured room of exactly `n_gaussians` flat Gaussians (float32), deterministic in `seed`.

    Layout: floor z = 0 over [-4, 4] x [-3, 3], walls at x = +-4 and y = +-3 up to z = 3, no ceiling,
    a shelf against one wall plus a table (with a ball and a box on it), boxes, cylinders and balls
    placed between the camera ellipse (semi-axes 1.8 x 1.2 around the z axis) and the walls.

    Each Gaussian's local axes are (tangent u, tangent v, normal): ``log_scales[:, 2]`` is the thin
    axis (5% of the in-plane sigma) and ``quats`` rotate local z onto the surface normal. In-plane
    sigmas are 0.7 x the sample spacing (neighbours overlap). Opacities are sigmoid 0.9..0.99.
    Degree >= 1 SH hold a small per-surface view-dependent term (rendered colour changes by ~0.03-0.05)
    plus per-Gaussian noise.

    Returns (model, meta) with meta keys: 'extent' (bounding-box diagonal, float), 'bounds'
    ((3,) min, (3,) max float64 tensors), 'center' ((3,) float64), 'room_size', 'camera_height',
    'camera_radii', 'spacing' (mean sample spacing), 'labels' ((N,) int64 surface label per
    Gaussian), 'label_names' (label -> name, e.g. 'floor', 'wall_x-', 'box_0'), 'objects' (layout),
    'seed', and 'means' (the model's means tensor itself, so make_trajectories can solve overlaps).
    """
    if n_gaussians < 500:
        raise ValueError("make_room needs at least 500 Gaussians")
    if not 0 <= sh_degree <= 3:
        raise ValueError("sh_degree must be 0..3")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED]))
    X, Y, Z = ROOM_SIZE
    hx, hy = X / 2, Y / 2
    objects = _place_objects(rng)
    sh_k = num_sh_coeffs(sh_degree)

    # Everything but the floor is sampled at a fixed spacing; the floor takes the remainder so that
    # the total is exact. Estimate the spacing from the area, then correct it once.
    obj_area = 0.0
    for o in objects:
        if o["kind"] in ("box", "shelf"):
            w, d, h = o["size"]
            obj_area += 2 * (w + d) * h + w * d
        elif o["kind"] == "cylinder":
            obj_area += 2 * np.pi * o["size"][0] * o["size"][1] + np.pi * o["size"][0] ** 2
        elif o["kind"] == "sphere":
            obj_area += 4 * np.pi * o["size"][0] ** 2
        else:
            obj_area += 2 * o["size"][0] * o["size"][1] + 4 * 0.2 * o["size"][2] + 0.8
    walls_area = 2 * (X + Y) * Z
    floor_area = X * Y
    spacing = math.sqrt((obj_area + walls_area + floor_area) / n_gaussians)

    state = rng.bit_generator.state
    for _ in range(2):
        rng.bit_generator.state = state
        sh_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5EED, 1]))
        surf = _Surfaces(rng, spacing, sh_k, sh_rng)
        surf.plane("wall_y-", (-hx, -hy, 0.0), (1, 0, 0), (0, 0, 1), X, Z)
        surf.plane("wall_x+", (hx, -hy, 0.0), (0, 1, 0), (0, 0, 1), Y, Z)
        surf.plane("wall_y+", (hx, hy, 0.0), (-1, 0, 0), (0, 0, 1), X, Z)
        surf.plane("wall_x-", (-hx, hy, 0.0), (0, -1, 0), (0, 0, 1), Y, Z)
        _build_objects(surf, objects, rng)
        remaining = n_gaussians - surf.count()
        target_floor = floor_area / spacing**2
        if remaining > 0.5 * target_floor:
            break
        spacing *= math.sqrt((surf.count() + target_floor) / n_gaussians)  # too dense: coarsen
    if remaining < 50:
        raise ValueError(f"n_gaussians={n_gaussians} is too small for the room's objects")
    surf.plane("floor", (-hx, -hy, 0.0), (1, 0, 0), (0, 1, 0), X, Y,
               texture=_Texture(rng, X, Y, busy=1.3), count=remaining)

    # --- assemble ---------------------------------------------------------------------------
    P = surf.parts
    means = np.concatenate([p["means"] for p in P])
    t1 = np.concatenate([p["t1"] for p in P])
    t2 = np.concatenate([p["t2"] for p in P])
    n = len(means)
    assert n == n_gaussians, (n, n_gaussians)
    nrm = np.cross(t1, t2)
    rot = np.stack([t1, t2, nrm], axis=2)  # columns: local x, y, z
    quats = _matrix_to_quat(rot)
    s1 = np.concatenate([p["s1"] for p in P]) * rng.uniform(0.9, 1.1, n)
    s2 = np.concatenate([p["s2"] for p in P]) * rng.uniform(0.9, 1.1, n)
    s3 = 0.05 * np.minimum(s1, s2)
    log_scales = np.log(np.stack([s1, s2, s3], 1))
    opacity_logits = rng.uniform(math.log(0.9 / 0.1), math.log(0.99 / 0.01), n)
    rgb = np.concatenate([p["rgb"] for p in P])
    sh = np.zeros((n, sh_k, 3))
    sh[:, 0] = (rgb - 0.5) / C0
    if sh_k > 1:
        view = np.concatenate([np.broadcast_to(p["view"], (len(p["means"]),) + p["view"].shape)
                               for p in P])
        sh[:, 1:] = view + sh_rng.normal(0.0, 0.02, (n, 15, 3))[:, : sh_k - 1]
        sh[:, 4:] *= 0.5  # degree 2-3 smaller still
    labels = np.concatenate([np.full(len(p["means"]), p["label"]) for p in P])

    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    model = GaussianModel(means=f32(means), quats=f32(quats), log_scales=f32(log_scales),
                          opacity_logits=f32(opacity_logits), sh=f32(sh))
    lo = torch.from_numpy(means.min(0))
    hi = torch.from_numpy(means.max(0))
    meta = {
        "extent": float((hi - lo).norm()),
        "bounds": (lo, hi),
        "center": 0.5 * (lo + hi),
        "room_size": ROOM_SIZE,
        "camera_height": CAMERA_HEIGHT,
        "camera_radii": CAMERA_RADII,
        "spacing": float(spacing),
        "labels": torch.from_numpy(labels.astype(np.int64)),
        "label_names": list(surf.label_names),
        "objects": [
            {"kind": o["kind"], "xy": tuple(float(v) for v in o["xy"]),
             "size": tuple(float(v) for v in o["size"]), "yaw": float(o["yaw"])}
            for o in objects
        ],
        "seed": int(seed),
        "means": model.means,
    }
    return model, meta


# ----------------------------------------------------------------------------------------------
# visibility and overlap
# ----------------------------------------------------------------------------------------------
def _means_of(model) -> torch.Tensor:
    if isinstance(model, GaussianModel):
        return model.means
    return torch.as_tensor(model)


def _visible_np(points: np.ndarray, Rs: np.ndarray, ts: np.ndarray, fx, fy, cx, cy, w, h,
                near: float = 0.05) -> np.ndarray:
    """Union over cameras of (z > near, projection inside the image) for points (N, 3).

    Works in homogeneous pixel coordinates (q = K (R p + t)), so no division is needed:
    0 <= q_x < w z and 0 <= q_y < h z with z > 0.
    """
    vis = np.zeros(len(points), dtype=bool)
    v = len(Rs)
    fx, fy, cx, cy, w, h = (np.broadcast_to(np.asarray(a, float), (v,)) for a in (fx, fy, cx, cy, w, h))
    # Columns as separate contiguous float32 arrays; elementwise products instead of a (N,3)@(3,3)
    # matmul, which BLAS may spread over threads (slow on a shared, busy CPU).
    px, py, pz = (np.ascontiguousarray(points[:, j], dtype=np.float32) for j in range(3))
    for i in range(v):
        K = np.array([[fx[i], 0.0, cx[i]], [0.0, fy[i], cy[i]], [0.0, 0.0, 1.0]])
        M = (K @ Rs[i]).astype(np.float32)
        b = (K @ ts[i]).astype(np.float32)
        z = px * M[2, 0] + py * M[2, 1] + pz * M[2, 2] + b[2]
        ok = z > near
        qx = px * M[0, 0] + py * M[0, 1] + pz * M[0, 2] + b[0]
        ok &= qx >= 0
        ok &= qx < w[i] * z
        qy = px * M[1, 0] + py * M[1, 1] + pz * M[1, 2] + b[1]
        ok &= qy >= 0
        ok &= qy < h[i] * z
        vis |= ok
    return vis


def visible_mask(model, cameras: list[Camera], near: float = 0.05) -> torch.Tensor:
    """(N,) bool: Gaussians whose mean is in front of (z > near) and projects inside the image of at
    least one camera. Frustum test on means only; occlusion is not modelled."""
    pts = _means_of(model).detach().to("cpu", torch.float64).numpy()
    if len(cameras) == 0:
        return torch.zeros(len(pts), dtype=torch.bool)
    Rs = np.stack([c.R.numpy() for c in cameras])
    ts = np.stack([c.t.numpy() for c in cameras])
    vis = _visible_np(pts, Rs, ts, [c.fx for c in cameras], [c.fy for c in cameras],
                      [c.cx for c in cameras], [c.cy for c in cameras],
                      [c.width for c in cameras], [c.height for c in cameras], near)
    return torch.from_numpy(vis)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 0.0


def overlap_fraction(model, cams_a: list[Camera], cams_b: list[Camera]) -> float:
    """Intersection-over-union of the Gaussians visible (see :func:`visible_mask`) from the two
    camera sets."""
    va = visible_mask(model, cams_a).numpy()
    vb = visible_mask(model, cams_b).numpy()
    return _iou(va, vb)


# ----------------------------------------------------------------------------------------------
# trajectories
# ----------------------------------------------------------------------------------------------
def _c2w(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations (V, 3, 3), OpenCV axes: looking along (yaw, pitch), world up +z
    shown at the top of the image, then rolled about the optical axis."""
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    up = np.array([0.0, 0.0, 1.0])
    x = _normalize(np.cross(f, up))  # image right
    y = np.cross(f, x)  # image down
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x2 = cr * x + sr * y
    y2 = -sr * x + cr * y
    return np.stack([x2, y2, f], axis=2)


class _Rig:
    """Camera poses along an elliptical arc: azimuth(i) = start + arc * (i + offset) / (n - 1), plus
    per-camera jitter drawn once (so the poses are a smooth function of start and arc)."""

    def __init__(self, rng, n, centre, radii, height, pitch_deg, *, pos_jitter=0.04,
                 ang_jitter_deg=2.0, radial_jitter=0.0, height_jitter=0.0):
        self.n = n
        self.centre = np.asarray(centre, float)
        self.radii = np.asarray(radii, float)
        self.rscale = 1.0 + rng.uniform(-radial_jitter, radial_jitter, n)
        self.height = height + rng.uniform(-height_jitter, height_jitter, n)
        self.dpos = rng.normal(0.0, pos_jitter, (n, 3))
        a = math.radians(ang_jitter_deg)
        self.dyaw = rng.normal(0.0, a, n)
        self.pitch = math.radians(pitch_deg) + rng.normal(0.0, 0.75 * a, n)
        self.roll = rng.normal(0.0, 0.5 * a, n)

    def poses(self, start: float, arc: float, offset: float = 0.0):
        frac = (np.arange(self.n) + offset) / (self.n - 1) if self.n > 1 else np.full(1, 0.5)
        az = start + arc * frac
        eye = np.stack([self.centre[0] + self.rscale * self.radii[0] * np.cos(az),
                        self.centre[1] + self.rscale * self.radii[1] * np.sin(az), self.height], 1)
        eye = eye + self.dpos
        return eye, _c2w(az + self.dyaw, self.pitch, self.roll)

    @staticmethod
    def w2c(eye, R_c2w):
        Rs = np.transpose(R_c2w, (0, 2, 1))
        return Rs, -np.einsum("vij,vj->vi", Rs, eye)


def make_trajectories(meta: dict, overlap: float, seed: int = 0, n_views: int = 24, n_test: int = 12,
                      width: int = 256, height: int = 192, fov_deg: float = 70.0, *,
                      arc_deg: float = 100.0, pitch_deg: float = -15.0, model=None,
                      tol: float = 0.005) -> tuple[list[Camera], list[Camera], list[Camera]]:
    """Two training trajectories A and B (n_views cameras each) and held-out test views (n_test).

    Cameras fly on an ellipse with semi-axes meta['camera_radii'] ((1.8, 1.2)) around meta['center']
    at height meta['camera_height'] (1.5), look outward along the azimuth, pitched `pitch_deg`
    (down), and are jittered per seed (position ~4 cm, yaw/pitch/roll ~2/1.5/1 deg). Each arc spans
    `arc_deg` of azimuth; B starts d degrees after A, d solved by a coarse scan plus bisection so
    that overlap_fraction(scene, A, B) -- IoU of the frustum-visible Gaussian sets (no occlusion) --
    is within `tol` of `overlap`; ValueError when that cannot get within 0.03 (targets 0.1-0.7 work).
    Scene means come from `model` or meta['means'].

    Test views are spread evenly over the azimuths covered by A and B together (including any gap
    between them), half a step off, with their own jitter plus +-12% radius and +-15 cm height
    variation, so none coincides with a training camera. `fov_deg` is the horizontal field of view.
    """
    if not 0.0 < overlap < 1.0:
        raise ValueError("overlap must be in (0, 1)")
    if n_views < 1:
        raise ValueError("n_views must be >= 1")
    pts = _means_of(model if model is not None else meta["means"]).detach().to("cpu").numpy()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A1]))
    centre = np.asarray(meta.get("center", np.zeros(3)), float)
    radii = meta.get("camera_radii", CAMERA_RADII)
    cam_h = float(meta.get("camera_height", CAMERA_HEIGHT))
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    intr = dict(fx=f, fy=f, cx=width / 2, cy=height / 2, width=int(width), height=int(height))
    arc = math.radians(arc_deg)

    start = float(rng.uniform(0, 2 * np.pi))
    rig_a = _Rig(rng, n_views, centre, radii, cam_h, pitch_deg)
    rig_b = _Rig(rng, n_views, centre, radii, cam_h, pitch_deg)
    rig_t = _Rig(rng, n_test, centre, radii, cam_h, pitch_deg, radial_jitter=0.12, height_jitter=0.15)
    # The search runs on a fixed subset of the means (IoU error ~0.005), the result is checked on all.
    sub = pts if len(pts) <= 15_000 else pts[rng.permutation(len(pts))[:15_000]]

    def vis(p, rig, s):
        Rs, ts = _Rig.w2c(*rig.poses(s, arc))
        return _visible_np(p, Rs, ts, f, f, width / 2, height / 2, width, height)

    def solve(p, lo, hi, v_lo, v_hi, iters):
        va = vis(p, rig_a, start)
        iou = lambda d: _iou(va, vis(p, rig_b, start + d))  # noqa: E731
        if lo is None:  # coarse scan over d in [0, 2 pi - arc] for the first downward crossing
            grid = np.linspace(0.0, 2 * np.pi - arc, 13)
            vals = [iou(grid[0])]
            for i in range(1, len(grid)):
                vals.append(iou(grid[i]))
                if vals[-2] >= overlap >= vals[-1]:
                    lo, hi, v_lo, v_hi = grid[i - 1], grid[i], vals[-2], vals[-1]
                    break
            else:
                j = int(np.argmin(np.abs(np.asarray(vals) - overlap)))
                return grid[j], vals[j], None
        d, v = lo, v_lo
        for _ in range(iters):
            # regula falsi step, safeguarded towards the middle
            w = (v_lo - overlap) / (v_lo - v_hi) if v_lo != v_hi else 0.5
            d = lo + min(max(w, 0.2), 0.8) * (hi - lo)
            v = iou(d)
            if abs(v - overlap) <= tol:
                break
            if v > overlap:
                lo, v_lo = d, v
            else:
                hi, v_hi = d, v
        return d, v, (lo, hi, v_lo, v_hi)

    d_sol, v, bracket = solve(sub, None, None, None, None, 25)
    if sub is not pts:
        va = vis(pts, rig_a, start)
        v = _iou(va, vis(pts, rig_b, start + d_sol))
        if abs(v - overlap) > tol and bracket is not None:
            # polish on all the means, inside a small bracket around the subset's answer
            step = 0.03 * arc
            lo, hi = max(d_sol - step, 0.0), d_sol + step
            v_lo, v_hi = _iou(va, vis(pts, rig_b, start + lo)), _iou(va, vis(pts, rig_b, start + hi))
            if v_lo >= overlap >= v_hi:
                d_sol, v, _ = solve(pts, lo, hi, v_lo, v_hi, 10)
    if abs(v - overlap) > 0.03:
        raise ValueError(f"cannot reach overlap {overlap:.3f} with arcs of {arc_deg} deg "
                         f"(closest {v:.3f}); try another arc_deg")

    def cams(rig, s, a, prefix, offset=0.0):
        eye, R_c2w = rig.poses(s, a, offset)
        return [Camera.from_c2w(torch.from_numpy(R_c2w[i]), torch.from_numpy(eye[i]),
                                name=f"{prefix}_{i:03d}", **intr) for i in range(rig.n)]

    cams_a = cams(rig_a, start, arc, "a")
    cams_b = cams(rig_b, start + d_sol, arc, "b")
    total = d_sol + arc  # azimuth range covered by A and B together
    if n_test > 1:  # n_test points at (k + 0.5) / n_test of the total range
        cams_test = cams(rig_t, start + 0.5 * total / n_test, total * (n_test - 1) / n_test, "test")
    elif n_test == 1:
        cams_test = cams(rig_t, start, total, "test")
    else:
        cams_test = []
    return cams_a, cams_b, cams_test


# ----------------------------------------------------------------------------------------------
# partial ("trained") models
# ----------------------------------------------------------------------------------------------
def make_partial_model(scene: GaussianModel, cameras: list[Camera], seed: int, *,
                       position_noise: float = 0.001, color_noise: float = 0.03,
                       opacity_noise: float = 0.3, drop_fraction: float = 0.05,
                       n_floaters: int = 300, scale_noise: float = 0.05,
                       return_index: bool = False):
    """A stand-in for a 3DGS model trained on `cameras` only.

    Keeps the scene Gaussians visible from `cameras` (:func:`visible_mask`), drops a random
    `drop_fraction` of them, and perturbs each attribute independently:

    * position: isotropic Gaussian noise with std ``position_noise * extent``, extent = bounding-box
      diagonal of the scene's means (meta['extent'], ~10.4 for make_room), so the default 0.001 is
      ~1 cm, ~0.2 of the sample spacing. Measured on a 40k-Gaussian room (two training views, PSNR
      against the scene, other noise at defaults): 0 -> ~30 dB, 0.001 -> 24-27 dB, 0.003 -> 19-22 dB;
      0.01 (~10 cm, 2 x the spacing) dissolves the surfaces;
    * SH: DC + N(0, color_noise / C0) (so rendered colour moves by ~color_noise), higher bands
      + N(0, 0.5 * color_noise / C1);
    * opacity logits + N(0, opacity_noise); log-scales + N(0, scale_noise).

    Adds `n_floaters` small, random-coloured, semi-transparent (opacity 0.1-0.5) Gaussians in the
    cameras' view volume (random pixel of a random camera, at 15-85% of the median scene depth of
    that camera), sigma 5-25% of the sample spacing.

    Deterministic in (seed, the visible set): the visible set is mixed into the seed, so even the
    same seed perturbs two different camera sets independently.
    Returns the model (float32, the scene's SH degree), or (model, index) with `return_index`:
    index (M,) int64 = scene row of each Gaussian, -1 for floaters.
    """
    vis = visible_mask(scene, cameras).numpy()
    idx = np.flatnonzero(vis)
    rng = np.random.default_rng(
        np.random.SeedSequence([int(seed), 0xC0FFEE, zlib.crc32(idx.astype(np.int64).tobytes())]))
    idx = idx[rng.random(len(idx)) >= drop_fraction]
    sub = scene.subset(torch.from_numpy(idx)).detach().to(dtype=torch.float32)
    m = len(idx)
    k = sub.sh.shape[1]

    ls = scene.log_scales.detach().double()
    spacing = float(torch.exp(ls.max(1).values.mean())) / _SIGMA if len(scene) else 0.0
    pts = scene.means.detach().double().numpy()
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0))) if len(pts) else 0.0
    means = sub.means.numpy().astype(np.float64) + rng.normal(0.0, position_noise * extent, (m, 3))
    sh = sub.sh.numpy().astype(np.float64)
    sh[:, 0] += rng.normal(0.0, color_noise / C0, (m, 3))
    if k > 1:
        sh[:, 1:] += rng.normal(0.0, 0.5 * color_noise / C1, (m, k - 1, 3))
    opac = sub.opacity_logits.numpy().astype(np.float64) + rng.normal(0.0, opacity_noise, m)
    log_scales = sub.log_scales.numpy().astype(np.float64) + rng.normal(0.0, scale_noise, (m, 3))
    quats = sub.quats.numpy().astype(np.float64)

    # floaters
    nf = int(n_floaters) if len(cameras) else 0
    if nf > 0:
        cam_i = rng.integers(0, len(cameras), nf)
        # median depth of the scene seen by each camera (on a subsample of the visible means)
        seen = pts[idx[:: max(1, len(idx) // 4000)]] if len(idx) else pts[:0]
        med = np.ones(len(cameras))
        for j, c in enumerate(cameras):
            R, t = c.R.numpy(), c.t.numpy()
            inside = _visible_np(seen, R[None], t[None], c.fx, c.fy, c.cx, c.cy, c.width, c.height)
            z = seen[inside] @ R[2] + t[2] if inside.any() else np.ones(1)
            med[j] = float(np.median(z))
        us = rng.uniform(0.0, 1.0, (nf, 2))
        depth = med[cam_i] * rng.uniform(0.15, 0.85, nf)
        fm = np.empty((nf, 3))
        for j in np.unique(cam_i):
            c = cameras[j]
            sel = cam_i == j
            uv = torch.from_numpy(us[sel] * np.array([c.width, c.height], dtype=np.float64))
            fm[sel] = c.unproject(uv, torch.from_numpy(depth[sel])).numpy()
        fq = _normalize(rng.standard_normal((nf, 4)))
        fq *= np.where(fq[:, :1] < 0, -1.0, 1.0)
        fs = np.log(spacing) + rng.uniform(np.log(0.05), np.log(0.25), (nf, 3))
        p = rng.uniform(0.1, 0.5, nf)
        fo = np.log(p / (1 - p))
        fsh = np.zeros((nf, k, 3))
        fsh[:, 0] = (rng.uniform(0.0, 1.0, (nf, 3)) - 0.5) / C0
        means = np.concatenate([means, fm])
        quats = np.concatenate([quats, fq])
        log_scales = np.concatenate([log_scales, fs])
        opac = np.concatenate([opac, fo])
        sh = np.concatenate([sh, fsh])
        idx = np.concatenate([idx, np.full(nf, -1)])

    f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    out = GaussianModel(means=f32(means), quats=f32(quats), log_scales=f32(log_scales),
                        opacity_logits=f32(opac), sh=f32(sh))
    if return_index:
        return out, torch.from_numpy(idx.astype(np.int64))
    return out


# ----------------------------------------------------------------------------------------------
# random similarity transform
# ----------------------------------------------------------------------------------------------
def random_sim3(seed: int, extent: float = DEFAULT_EXTENT, scale_range: tuple[float, float] = (0.2, 5.0)
                ) -> tuple[float, torch.Tensor, torch.Tensor]:
    """(scale, R, t): scale log-uniform in `scale_range`, R uniform on SO(3) (normalised Gaussian
    quaternion), t a uniformly random direction times a length uniform in [0.5, 1.5] * extent.
    R and t are float64 tensors; x' = scale * R @ x + t."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x513]))
    lo, hi = scale_range
    scale = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    q = rng.standard_normal(4)
    R = _quat_to_matrix(q / np.linalg.norm(q))
    d = rng.standard_normal(3)
    t = d / np.linalg.norm(d) * rng.uniform(0.5, 1.5) * extent
    return scale, torch.from_numpy(R), torch.from_numpy(t)
