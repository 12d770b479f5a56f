"""Small synthetic scenes shared by the matching tests."""

import numpy as np
import torch

from photoreg.geometry.sh import C0
from photoreg.model import GaussianModel


def corner_scene(seed=0, L=1.5, h=1.0, n_base=1200, n_blob=800):
    """Room corner: floor z=0 (x in [-L, L], y in [-h, h]), back wall y=h, side wall x=-L: a grey
    base coat of flat Gaussians plus random grey-level blobs just in front of it (texture)."""
    g = np.random.default_rng(seed)
    area = np.array([4 * L * h, 4 * L * h, 4 * h * h])

    def on_faces(n, s_lo, s_hi, flat, off):
        face = g.choice(3, n, p=area / area.sum())
        u, v = g.uniform(0, 1, (2, n))
        x, y, z = (2 * u - 1) * L, (2 * v - 1) * h, 2 * v * h
        p = np.select([face[:, None] == 0, face[:, None] == 1],
                      [np.stack([x, y, np.full(n, off)], 1), np.stack([x, np.full(n, h - off), z], 1)],
                      np.stack([np.full(n, -L + off), y, z], 1))
        s = g.uniform(s_lo, s_hi, n)
        ls = np.log(np.stack([s, s, s], 1))
        ls[np.arange(n), np.array([2, 1, 0])[face]] = np.log(flat)
        return p, ls

    pb, lb = on_faces(n_base, 0.07, 0.1, 0.01, 0.0)
    pk, lk = on_faces(n_blob, 0.03, 0.08, 0.005, 0.01)
    cb = 0.5 + g.normal(0, 0.02, (n_base, 1)) * np.ones((1, 3))
    ck = g.uniform(0.05, 0.95, (n_blob, 1)) * np.ones((1, 3)) + g.normal(0, 0.05, (n_blob, 3))
    p, ls = np.concatenate([pb, pk]), np.concatenate([lb, lk])
    c = np.clip(np.concatenate([cb, ck]), 0, 1)
    n = len(p)
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    return GaussianModel(torch.tensor(p, dtype=torch.float32), q, torch.tensor(ls, dtype=torch.float32),
                         torch.full((n,), 4.0), torch.tensor((c - 0.5) / C0, dtype=torch.float32)[:, None, :])


def shell_object(seed=0, n=6000, radius=1.0, center=(0.0, 0.0, 0.0)):
    """A textured sphere shell of small isotropic Gaussians: what a trained object is (a surface with
    nothing inside), with colour blobs so that renders have detail."""
    g = np.random.default_rng(seed)
    d = g.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = np.asarray(center) + radius * d
    blobs = g.normal(size=(40, 3))
    blobs /= np.linalg.norm(blobs, axis=1, keepdims=True)
    colours = g.uniform(0.05, 0.95, (40, 3))
    c = colours[np.argmax(d @ blobs.T, axis=1)] + g.normal(0, 0.03, (n, 3))
    s = np.full((n, 3), np.log(0.035 * radius))
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    return GaussianModel(torch.tensor(p, dtype=torch.float32), q, torch.tensor(s, dtype=torch.float32),
                         torch.full((n,), 4.0), torch.tensor((np.clip(c, 0, 1) - 0.5) / C0, dtype=torch.float32)[:, None, :])
