"""The procedural demo scene: determinism, overlap control, partial models, orientation, random Sim(3)."""

import math

import numpy as np
import pytest
import torch

from photoreg.camera import Camera
from photoreg.demo.scene import (
    make_partial_model,
    make_room,
    make_trajectories,
    overlap_fraction,
    random_sim3,
    visible_mask,
)

N = 8000


@pytest.fixture(scope="module")
def room():
    return make_room(seed=0, n_gaussians=N)


@pytest.fixture(scope="module")
def trajectories(room):
    model, meta = room
    return make_trajectories(meta, 0.3, seed=0, n_views=12, n_test=6, width=128, height=96)


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a.tensors().values(), b.tensors().values()))


def _quat_rotate(q, v):
    """Rotate vectors v (N, 3) by unit quaternions q (N, 4), w x y z."""
    w, xyz = q[:, :1], q[:, 1:]
    t = 2 * torch.linalg.cross(xyz, v, dim=1)
    return v + w * t + torch.linalg.cross(xyz, t, dim=1)


def test_room_shape_and_meta(room):
    model, meta = room
    assert len(model) == N
    assert model.sh.shape == (N, 4, 3) and model.means.dtype == torch.float32
    assert torch.isfinite(model.means).all() and model.finite_mask().all()
    lo, hi = meta["bounds"]
    assert torch.allclose(lo, torch.tensor([-4.0, -3.0, 0.0], dtype=lo.dtype), atol=0.05)
    assert torch.allclose(hi, torch.tensor([4.0, 3.0, 3.0], dtype=hi.dtype), atol=0.05)
    assert meta["extent"] == pytest.approx(float((hi - lo).norm()))
    assert 10.0 < meta["extent"] < 11.0
    assert torch.allclose(meta["center"], 0.5 * (lo + hi))
    assert meta["labels"].shape == (N,) and "floor" in meta["label_names"]
    assert sum(o["kind"] != "shelf" for o in meta["objects"]) >= 6
    op = model.opacities
    assert float(op.min()) >= 0.9 - 1e-4 and float(op.max()) <= 0.99 + 1e-4
    norms = model.quats.norm(dim=1)
    assert torch.allclose(norms, torch.ones_like(norms), atol=1e-5)
    # view-dependent colour present but small
    rest = model.sh[:, 1:].abs()
    assert 0.005 < float(rest.mean()) < 0.1


def test_room_sh_degree_option():
    m0, _ = make_room(seed=0, n_gaussians=2000, sh_degree=0)
    m3, _ = make_room(seed=0, n_gaussians=2000, sh_degree=3)
    assert m0.sh.shape == (2000, 1, 3) and m3.sh.shape == (2000, 16, 3)
    m1, _ = make_room(seed=0, n_gaussians=2000, sh_degree=1)
    assert torch.equal(m0.means, m3.means) and torch.equal(m0.sh[:, 0], m3.sh[:, 0])
    assert torch.equal(m1.sh, m3.sh[:, :4])


def test_room_determinism(room):
    model, meta = room
    again, meta2 = make_room(seed=0, n_gaussians=N)
    assert _same(model, again)
    assert torch.equal(meta["labels"], meta2["labels"])
    other, _ = make_room(seed=1, n_gaussians=N)
    assert not torch.equal(model.means, other.means)
    assert not torch.equal(model.sh, other.sh)


def test_thin_axis_is_surface_normal(room):
    model, meta = room
    ls = model.log_scales
    assert (ls[:, 2] < ls[:, 0] - 1.0).all() and (ls[:, 2] < ls[:, 1] - 1.0).all()
    ez = torch.tensor([[0.0, 0.0, 1.0]]).expand(N, 3)
    normal = _quat_rotate(model.quats, ez)
    floor = meta["labels"] == meta["label_names"].index("floor")
    assert int(floor.sum()) > 0.2 * N
    assert torch.allclose(model.means[floor, 2], torch.zeros(int(floor.sum())), atol=1e-6)
    assert (normal[floor, 2].abs() > 1 - 1e-5).all()
    for name, axis in (("wall_x-", 0), ("wall_x+", 0), ("wall_y-", 1), ("wall_y+", 1)):
        sel = meta["labels"] == meta["label_names"].index(name)
        assert (normal[sel, axis].abs() > 1 - 1e-5).all(), name


def test_visible_mask_basics():
    cam = Camera.from_c2w(torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64),
                          fx=50.0, fy=50.0, cx=32.0, cy=24.0, width=64, height=48)
    pts = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [10.0, 0.0, 1.0], [0.5, 0.4, 2.0]])
    assert visible_mask(pts, [cam]).tolist() == [True, False, False, True]
    assert visible_mask(pts, []).tolist() == [False] * 4


@pytest.mark.parametrize("target", [0.1, 0.3, 0.5])
def test_overlap_hits_target(room, target):
    model, meta = room
    a, b, test = make_trajectories(meta, target, seed=3, n_views=12, n_test=6, width=128, height=96)
    assert len(a) == len(b) == 12 and len(test) == 6
    assert abs(overlap_fraction(model, a, b) - target) < 0.03


def test_trajectory_geometry_and_determinism(room, trajectories):
    model, meta = room
    a, b, test = trajectories
    a2, b2, test2 = make_trajectories(meta, 0.3, seed=0, n_views=12, n_test=6, width=128, height=96)
    for c1, c2 in zip(a + b + test, a2 + b2 + test2):
        assert torch.equal(c1.R, c2.R) and torch.equal(c1.t, c2.t)
    a3, _, _ = make_trajectories(meta, 0.3, seed=1, n_views=12, n_test=6, width=128, height=96)
    assert not torch.equal(a[0].t, a3[0].t)
    train_centres = torch.stack([c.center for c in a + b])
    for c in a + b + test:
        assert c.width == 128 and c.height == 96
        ctr = c.center
        assert abs(float(ctr[2]) - 1.5) < 0.4
        assert float(ctr[:2].norm()) < 2.3  # inside the room, on the camera ellipse
        R = c.R_c2w
        assert torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-9)
        assert float(torch.det(R)) > 0.999
        fwd, down = R[:, 2], R[:, 1]
        assert float(fwd[2]) < 0  # looking slightly down
        assert float(down[2]) < -0.8  # world up is the top of the image
        assert float(fwd[:2] @ ctr[:2]) > 0  # looking outward
    for c in test:
        assert float((train_centres - c.center).norm(dim=1).min()) > 1e-3
    # every camera sees a good part of the scene
    for c in a + b + test:
        assert int(visible_mask(model, [c]).sum()) > 0.03 * N


def test_partial_models(room, trajectories):
    model, meta = room
    a, b, _ = trajectories
    ma, ia = make_partial_model(model, a, seed=1, return_index=True)
    mb, ib = make_partial_model(model, b, seed=2, return_index=True)
    va, vb = visible_mask(model, a), visible_mask(model, b)
    for m, idx, vis in ((ma, ia, va), (mb, ib, vb)):
        assert len(m) == len(idx) and m.sh.shape[1:] == model.sh.shape[1:]
        real = idx[idx >= 0]
        assert int((idx < 0).sum()) == 300  # floaters
        assert vis[real].all()  # only Gaussians visible from its own cameras
        kept = len(real) / int(vis.sum())
        assert 0.9 < kept < 0.99  # 5% dropped
        assert len(torch.unique(real)) == len(real)
        # perturbed, but only a little
        d = (m.means[idx >= 0] - model.means[real]).norm(dim=1)
        assert 0 < float(d.median()) < 0.05
        floaters = m.means[idx < 0]
        assert visible_mask(floaters, a if m is ma else b).float().mean() > 0.95
        assert float(m.opacities[idx < 0].max()) < 0.6
    # the overlap is present in both but perturbed independently
    both = np.intersect1d(ia[ia >= 0].numpy(), ib[ib >= 0].numpy())
    assert len(both) > 0.05 * N
    pos_a = {int(k): i for i, k in enumerate(ia.tolist()) if k >= 0}
    pos_b = {int(k): i for i, k in enumerate(ib.tolist()) if k >= 0}
    ra = torch.tensor([pos_a[k] for k in both])
    rb = torch.tensor([pos_b[k] for k in both])
    assert (ma.means[ra] != mb.means[rb]).any(dim=1).float().mean() > 0.99
    assert (ma.sh[ra, 0] != mb.sh[rb, 0]).any(dim=1).float().mean() > 0.99
    assert (ma.opacity_logits[ra] != mb.opacity_logits[rb]).float().mean() > 0.99
    # the same seed with other cameras still perturbs independently
    mb1, ib1 = make_partial_model(model, b, seed=1, return_index=True)
    both1 = np.intersect1d(ia[ia >= 0].numpy(), ib1[ib1 >= 0].numpy())
    pos_b1 = {int(k): i for i, k in enumerate(ib1.tolist()) if k >= 0}
    ra1 = torch.tensor([pos_a[k] for k in both1])
    rb1 = torch.tensor([pos_b1[k] for k in both1])
    assert (ma.means[ra1] != mb1.means[rb1]).any(dim=1).float().mean() > 0.99
    # deterministic; plain call returns just the model
    again = make_partial_model(model, a, seed=1)
    assert _same(again, ma)
    assert not _same(make_partial_model(model, a, seed=5), ma)


def test_partial_model_noise_free():
    model, meta = make_room(seed=2, n_gaussians=2000)
    cams, _, _ = make_trajectories(meta, 0.5, seed=2, n_views=6, n_test=0, width=64, height=48)
    m, idx = make_partial_model(model, cams, seed=0, position_noise=0, color_noise=0, opacity_noise=0,
                                drop_fraction=0, n_floaters=0, scale_noise=0, return_index=True)
    assert torch.equal(idx, torch.nonzero(visible_mask(model, cams)).squeeze(1))
    assert _same(m, model.subset(idx))


def test_random_sim3():
    scales = []
    for seed in range(200):
        s, R, t = random_sim3(seed)
        assert R.dtype == torch.float64 and R.shape == (3, 3) and t.shape == (3,)
        assert 0.2 <= s <= 5.0
        assert torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12)
        assert float(torch.det(R)) == pytest.approx(1.0, abs=1e-12)
        assert 0.4 * 10 < float(t.norm()) < 1.6 * 11
        scales.append(s)
    logs = np.log(scales)
    assert logs.min() < math.log(0.3) and logs.max() > math.log(3.5)
    assert abs(logs.mean()) < 0.3  # log-uniform is symmetric about log 1
    s1, R1, t1 = random_sim3(7)
    s2, R2, t2 = random_sim3(7)
    assert s1 == s2 and torch.equal(R1, R2) and torch.equal(t1, t2)
    s3, R3, _ = random_sim3(8)
    assert s3 != s1 and not torch.equal(R3, R1)
    _, _, t4 = random_sim3(7, extent=1.0)
    assert 0.5 <= float(t4.norm()) <= 1.5
