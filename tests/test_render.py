"""Renderer behaviour against independent oracles.

Oracles: Sim(3) invariance (render(T(G), T(cam)) == render(G, cam), depth * s), the pinhole model
and the closed-form 2D Gaussian (computed by hand here from fx, fy, cx, cy), the dense reference
compositor for the tiled/compiled ones, and central finite differences for gradients.
"""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from photoreg.camera import Camera
from photoreg.geometry.sim3 import Sim3
from photoreg.geometry.transform import transform_model
from photoreg.model import GaussianModel
from photoreg.rendering import render
from photoreg.rendering.projection import project
from photoreg.rendering.torch_backend import composite_dense, composite_tiled

F64 = torch.float64
C0 = 0.5 / math.sqrt(math.pi)  # degree-0 real SH constant
ALPHA_MIN = 1.0 / 255.0

try:
    from photoreg.rendering import numba_backend  # noqa: F401

    HAVE_NUMBA, NUMBA_WHY = True, ""
except Exception as e:  # ImportError, or a broken module while it is being worked on
    HAVE_NUMBA, NUMBA_WHY = False, f"photoreg.rendering.numba_backend does not import: {e!r}"

needs_numba = pytest.mark.skipif(not HAVE_NUMBA, reason=NUMBA_WHY or "numba backend unavailable")


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------

def make_camera(width=48, height=40, fx=44.0, fy=47.0, cx=None, cy=None, rotvec=(0.3, -0.4, 0.2),
                center=(0.5, -1.0, 0.3)):
    R_c2w = Rotation.from_rotvec(rotvec).as_matrix()
    cx = width / 2 - 0.7 if cx is None else cx
    cy = height / 2 + 0.4 if cy is None else cy
    return Camera.from_c2w(R_c2w, center, fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height)


def cam_to_world(cam, pc):
    """Camera coordinates (N, 3) -> world points, by hand: X = R^T (x_c - t)."""
    return (torch.as_tensor(pc, dtype=F64) - cam.t) @ cam.R


def random_scene(cam, n, degree, seed, z=(3.0, 6.0), log_scale=(-3.2, -2.0), opacity=(-1.0, 2.0),
                 fill=0.9, dtype=F64):
    """n Gaussians well inside cam's view, between depths z[0] and z[1]."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *s: torch.rand(*s, generator=g, dtype=F64)  # noqa: E731
    zc = z[0] + (z[1] - z[0]) * u(n)
    px = (u(n) * 2 - 1) * fill * cam.width / 2 + cam.cx
    py = (u(n) * 2 - 1) * fill * cam.height / 2 + cam.cy
    pc = torch.stack([(px - cam.cx) / cam.fx * zc, (py - cam.cy) / cam.fy * zc, zc], 1)
    q = torch.randn(n, 4, generator=g, dtype=F64)
    k = (degree + 1) ** 2
    sh = torch.randn(n, k, 3, generator=g, dtype=F64) * 0.3
    sh[:, 0] = (u(n, 3) - 0.5) * 2.5
    return GaussianModel(
        means=cam_to_world(cam, pc).to(dtype),
        quats=(q / q.norm(dim=1, keepdim=True)).to(dtype),
        log_scales=(log_scale[0] + (log_scale[1] - log_scale[0]) * u(n, 3)).to(dtype),
        opacity_logits=(opacity[0] + (opacity[1] - opacity[0]) * u(n)).to(dtype),
        sh=sh.to(dtype),
    )


def sim3(s, rotvec, t):
    return Sim3(torch.tensor(float(s), dtype=F64), torch.tensor(Rotation.from_rotvec(rotvec).as_matrix()),
                torch.tensor(np.asarray(t, dtype=np.float64)))


def single_gaussian(point, sigma, opacity, dc=(0.3, -0.2, 0.6), quat=(1.0, 0.0, 0.0, 0.0), log_scales=None):
    ls = torch.full((1, 3), math.log(sigma), dtype=F64) if log_scales is None else torch.tensor([log_scales], dtype=F64)
    sh = torch.tensor(dc, dtype=F64).reshape(1, 1, 3)
    return GaussianModel(
        means=torch.as_tensor(point, dtype=F64).reshape(1, 3),
        quats=torch.tensor([quat], dtype=F64),
        log_scales=ls,
        opacity_logits=torch.tensor([math.log(opacity / (1 - opacity))], dtype=F64),
        sh=sh,
    )


BACKENDS = ["dense", "torch"] + (["numba"] if HAVE_NUMBA else [])


# --------------------------------------------------------------------------------------------
# render equivalence under Sim(3)
# --------------------------------------------------------------------------------------------

EQUIV_TRANSFORMS = [
    sim3(0.2, [0.3, -1.0, 0.4], [1.0, 2.0, -3.0]),
    sim3(5.0, [2.0, 0.5, -0.7], [-0.5, 0.0, 4.0]),
    sim3(1.3, [0.0, 0.0, math.pi], [10.0, -20.0, 5.0]),
]


@pytest.fixture(scope="module")
def equiv_scene():
    cam = make_camera()
    m = random_scene(cam, 300, 3, seed=0)
    return cam, m, render(m, cam, backend="dense", near=1e-3, background=(0.1, 0.2, 0.3))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("ti", range(len(EQUIV_TRANSFORMS)))
def test_render_equivalence_under_sim3(equiv_scene, backend, ti):
    cam, m, _ = equiv_scene
    T = EQUIV_TRANSFORMS[ti]
    bg = (0.1, 0.2, 0.3)
    ref = render(m, cam, backend=backend, near=1e-3, background=bg)
    out = render(transform_model(m, T), T.apply_to_camera(cam), backend=backend, near=1e-3, background=bg)
    assert ref.alpha.max() > 0.9 and (ref.alpha < 1e-3).any()  # the scene covers part of the image
    torch.testing.assert_close(out.rgb, ref.rgb, rtol=0, atol=1e-4)
    torch.testing.assert_close(out.alpha, ref.alpha, rtol=0, atol=1e-6)
    s = float(T.scale)
    covered = ref.alpha > 1e-6
    torch.testing.assert_close(out.depth[covered], s * ref.depth[covered], rtol=1e-4, atol=0)
    assert (out.depth[~covered] == 0).all()
    assert ((ref.depth[covered] > 3.0 - 1e-9) & (ref.depth[covered] < 6.0 + 1e-9)).all()


def test_render_equivalence_backends_agree(equiv_scene):
    cam, m, dense = equiv_scene
    for backend in BACKENDS[1:]:
        out = render(m, cam, backend=backend, near=1e-3, background=(0.1, 0.2, 0.3))
        torch.testing.assert_close(out.rgb, dense.rgb, rtol=0, atol=1e-6)
        torch.testing.assert_close(out.alpha, dense.alpha, rtol=0, atol=1e-6)


# --------------------------------------------------------------------------------------------
# geometry of a single Gaussian: pinhole projection and the closed-form profile
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("uvz", [(17.3, 22.8, 4.0), (30.55, 9.1, 2.5), (24.1, 20.05, 7.0)])
def test_single_gaussian_lands_on_pinhole_pixel(backend, uvz):
    u, v, z = uvz
    cam = make_camera()
    # the 3D point whose pinhole projection is (u, v): x_c = ((u - cx) z / fx, (v - cy) z / fy, z)
    X = cam_to_world(cam, [[(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z]])
    sigma = 1.6 * z / cam.fx  # about 1.6 px
    out = render(single_gaussian(X[0], sigma, 0.9), cam, backend=backend)
    a = out.alpha
    i, j = divmod(int(a.argmax()), cam.width)
    assert (i, j) == (math.floor(v), math.floor(u))  # pixel (row i, col j) covers [j, j+1) x [i, i+1)
    ii, jj = torch.meshgrid(torch.arange(cam.height, dtype=F64), torch.arange(cam.width, dtype=F64), indexing="ij")
    cu = float((a * (jj + 0.5)).sum() / a.sum())
    cv = float((a * (ii + 0.5)).sum() / a.sum())
    assert abs(cu - u) < 0.05 and abs(cv - v) < 0.05, (cu, cv, u, v)
    # depth is the point's camera depth wherever it shows
    torch.testing.assert_close(out.depth[a > 0], torch.full_like(out.depth[a > 0], z), rtol=1e-12, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pixel_centre_convention(backend):
    # a point projecting exactly onto the centre of pixel (row 14, col 21) gives a symmetric image
    cam = make_camera(fx=40.0, fy=40.0)
    u, v, z = 21.5, 14.5, 4.0
    X = cam_to_world(cam, [[(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z]])
    a = render(single_gaussian(X[0], 0.12, 0.8), cam, backend=backend).alpha
    for d in (1, 2, 3):
        torch.testing.assert_close(a[14, 21 - d], a[14, 21 + d], rtol=1e-9, atol=0)
        torch.testing.assert_close(a[14 - d, 21], a[14 + d, 21], rtol=1e-9, atol=0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("sigma_z_o", [(0.05, 4.0, 0.9), (0.2, 5.0, 0.6), (0.01, 3.0, 0.95)])
def test_isotropic_profile_closed_form(backend, sigma_z_o):
    sigma, z, o = sigma_z_o
    f = 42.0
    cam = make_camera(fx=f, fy=f, cx=23.3, cy=19.6)
    X = cam_to_world(cam, [[0.0, 0.0, z]])  # on the optical axis: the EWA Jacobian is diag(f/z)
    dc = (0.3, -0.2, 0.6)
    out = render(single_gaussian(X[0], sigma, o, dc=dc), cam, backend=backend)
    s2 = (f * sigma / z) ** 2 + 0.3
    ii, jj = torch.meshgrid(torch.arange(cam.height, dtype=F64), torch.arange(cam.width, dtype=F64), indexing="ij")
    r2 = (jj + 0.5 - 23.3) ** 2 + (ii + 0.5 - 19.6) ** 2
    want = o * torch.exp(-0.5 * r2 / s2)
    inside = want > 1.5 * ALPHA_MIN
    assert inside.sum() >= 5
    torch.testing.assert_close(out.alpha[inside], want[inside], rtol=1e-9, atol=0)
    assert (out.alpha[want < 0.5 * ALPHA_MIN] == 0).all()
    colour = torch.tensor(dc, dtype=F64) * C0 + 0.5
    torch.testing.assert_close(out.rgb[inside], want[inside, None] * colour, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_anisotropic_profile_closed_form(backend):
    # an ellipsoid on the optical axis, turned by phi about the viewing direction
    f, z, o, phi = 40.0, 4.0, 0.85, 0.6
    sx, sy = 0.25, 0.08  # world units
    cam = make_camera(fx=f, fy=f, cx=24.2, cy=19.9)
    X = cam_to_world(cam, [[0.0, 0.0, z]])
    R_world = cam.R.T @ torch.tensor(Rotation.from_rotvec([0, 0, phi]).as_matrix())  # camera z-turn, in world
    q = Rotation.from_matrix(R_world.numpy()).as_quat(scalar_first=True)
    m = single_gaussian(X[0], 1.0, o, quat=tuple(q), log_scales=(math.log(sx), math.log(sy), math.log(0.1)))
    out = render(m, cam, backend=backend)
    c, s = math.cos(phi), math.sin(phi)
    Rp = np.array([[c, -s], [s, c]])
    cov = Rp @ np.diag([(f * sx / z) ** 2, (f * sy / z) ** 2]) @ Rp.T + 0.3 * np.eye(2)
    P = torch.tensor(np.linalg.inv(cov))
    ii, jj = torch.meshgrid(torch.arange(cam.height, dtype=F64), torch.arange(cam.width, dtype=F64), indexing="ij")
    d = torch.stack([jj + 0.5 - 24.2, ii + 0.5 - 19.9], -1)
    want = o * torch.exp(-0.5 * torch.einsum("hwi,ij,hwj->hw", d, P, d))
    inside = want > 1.5 * ALPHA_MIN
    torch.testing.assert_close(out.alpha[inside], want[inside], rtol=1e-9, atol=0)


def test_near_plane_and_behind_camera_culled():
    cam = make_camera()
    m = single_gaussian(cam_to_world(cam, [[0.0, 0.0, -2.0]])[0], 0.1, 0.9)
    for backend in BACKENDS:
        assert render(m, cam, backend=backend).alpha.max() == 0
    m = single_gaussian(cam_to_world(cam, [[0.0, 0.0, 0.5]])[0], 0.01, 0.9)
    assert render(m, cam, backend="dense", near=1.0).alpha.max() == 0
    assert render(m, cam, backend="dense", near=0.1).alpha.max() > 0.5


def test_front_to_back_order():
    # an opaque red Gaussian in front of a green one hides it, whatever their order in the model
    cam = make_camera(fx=40.0, fy=40.0)
    red = single_gaussian(cam_to_world(cam, [[0.0, 0.0, 3.0]])[0], 0.3, 0.99, dc=(1.5, -1.8, -1.8))
    green = single_gaussian(cam_to_world(cam, [[0.0, 0.0, 5.0]])[0], 0.5, 0.99, dc=(-1.8, 1.5, -1.8))
    for pair in ([red, green], [green, red]):
        m = GaussianModel.concatenate(pair)
        for backend in BACKENDS:
            out = render(m, cam, backend=backend)
            i, j = int(cam.cy), int(cam.cx)
            assert out.rgb[i, j, 0] > 0.9 and out.rgb[i, j, 1] < 0.05, backend
            assert abs(float(out.depth[i, j]) - 3.0) < 0.1


# --------------------------------------------------------------------------------------------
# tiled and compiled compositors vs the dense reference
# --------------------------------------------------------------------------------------------

KEYS = ("means", "quats", "log_scales", "opacity_logits", "sh")


def _project(m, cam):
    return project(m.means, m.quats, m.log_scales, m.opacity_logits, m.sh, cam)


def _composite_and_grads(m, cam, composite, seed=0, background=(0.2, 0.1, 0.3), **kw):
    leaves = {k: v.detach().clone().requires_grad_(True) for k, v in m.tensors().items()}
    p = _project(GaussianModel(**leaves), cam)
    bg = torch.tensor(background, dtype=F64)
    rgb, dep, alpha = composite(p.means2d, p.conics, p.colors, p.opacities, p.depths, p.radii,
                                cam.width, cam.height, bg, **kw)
    g = torch.Generator().manual_seed(seed)
    loss = ((torch.randn(rgb.shape, generator=g, dtype=F64) * rgb).sum()
            + (torch.randn(dep.shape, generator=g, dtype=F64) * dep).sum() * 0.1
            + (torch.randn(alpha.shape, generator=g, dtype=F64) * alpha).sum())
    grads = torch.autograd.grad(loss, [leaves[k] for k in KEYS])
    return (rgb.detach(), dep.detach(), alpha.detach()), dict(zip(KEYS, grads)), p


def _all_pairs_transmittance(p, width, height):
    """Per-pixel product of (1 - alpha) over every Gaussian, with no early stop (numpy, by hand)."""
    m = p.means2d.detach().numpy()
    cn = p.conics.detach().numpy()
    o = p.opacities.detach().numpy()
    live = p.radii.numpy() > 0
    jj, ii = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dx = jj.reshape(-1, 1) - m[live, 0]
    dy = ii.reshape(-1, 1) - m[live, 1]
    sig = 0.5 * (cn[live, 0] * dx * dx + cn[live, 2] * dy * dy) + cn[live, 1] * dx * dy
    a = np.minimum(0.99, o[live] * np.exp(-sig))
    a = np.where((sig >= 0) & (a >= ALPHA_MIN), a, 0.0)
    return np.prod(1 - a, axis=1).reshape(height, width)


def _assert_grads_close(ga, gb, rtol=1e-5):
    for k in KEYS:
        scale = float(gb[k].abs().max())
        assert scale > 0, k
        torch.testing.assert_close(ga[k], gb[k], rtol=rtol, atol=rtol * scale, msg=lambda s, k=k: f"{k}: {s}")


SCENES = {
    # name: (width, height, n, degree, log-scale range, opacity-logit range)
    "sparse": (37, 29, 150, 2, (-3.0, -2.0), (-1.0, 2.0)),
    "dense": (37, 29, 400, 1, (-2.3, -1.5), (2.0, 4.0)),
}


@pytest.fixture(scope="module", params=list(SCENES))
def scene_refs(request):
    w, h, n, degree, ls, op = SCENES[request.param]
    cam = make_camera(width=w, height=h, fx=40.0, fy=41.0)
    m = random_scene(cam, n, degree, seed=3, log_scale=ls, opacity=op, fill=1.05)
    fwd, grads, p = _composite_and_grads(m, cam, composite_dense)
    return request.param, cam, m, fwd, grads, p


@pytest.mark.parametrize("chunk", [512, 7])
def test_tiled_matches_dense(scene_refs, chunk):
    name, cam, m, (rgb, dep, alpha), grads, p = scene_refs
    (rgb2, dep2, alpha2), grads2, _ = _composite_and_grads(m, cam, composite_tiled, chunk=chunk)
    torch.testing.assert_close(rgb2, rgb, rtol=0, atol=1e-6)
    torch.testing.assert_close(dep2, dep, rtol=0, atol=1e-6 * float(dep.abs().max()))
    torch.testing.assert_close(alpha2, alpha, rtol=0, atol=1e-6)
    _assert_grads_close(grads2, grads)
    if name == "dense":
        # the 1e-4 transmittance stop really acts here: without it some pixels would go below 1e-4
        T_all = _all_pairs_transmittance(p, cam.width, cam.height)
        assert (T_all < 1e-4).sum() > 20
        assert (alpha > 0.999).sum() > 20
        # ... and composited transmittance never goes to 1e-4 or below
        assert float((1 - alpha).min()) > 1e-4


def _footprint_edge_case():
    """One 2D Gaussian whose alpha is still >= 1/255 one pixel beyond its 3-sigma square footprint,
    and that pixel lies in the next tile (the footprint ends at x = 15.98 < 16)."""
    vx, vy = (5.0 / 3.0) ** 2, 0.5  # 3 sqrt(var_x) = 5 = radius exactly
    args = (torch.tensor([[10.98, 8.5]], dtype=F64), torch.tensor([[1 / vx, 0.0, 1 / vy]], dtype=F64),
            torch.ones(1, 3, dtype=F64), torch.tensor([0.99], dtype=F64), torch.tensor([2.0], dtype=F64),
            torch.tensor([5.0], dtype=F64), 32, 16)
    raw = 0.99 * math.exp(-0.5 * (16.5 - 10.98) ** 2 / vx)  # pixel (row 8, col 16), dy = 0
    assert raw > ALPHA_MIN  # the case really tests the tile rule
    return args


def test_tile_footprint_rule_same_in_all_compositors():
    args = _footprint_edge_case()
    dense = composite_dense(*args)
    assert float(dense[2][8, 15]) > 0.02 and float(dense[2][8, 16]) == 0.0  # tile (0, 0) only
    for out in [composite_tiled(*args)] + ([numba_backend.composite(*args)] if HAVE_NUMBA else []):
        for a, b in zip(out, dense):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12)


@needs_numba
def test_numba_matches_dense(scene_refs):
    from photoreg.rendering.numba_backend import composite

    name, cam, m, (rgb, dep, alpha), grads, _ = scene_refs
    (rgb2, dep2, alpha2), grads2, _ = _composite_and_grads(m, cam, composite)
    torch.testing.assert_close(rgb2, rgb, rtol=0, atol=1e-6)
    torch.testing.assert_close(dep2, dep, rtol=0, atol=1e-6 * float(dep.abs().max()))
    torch.testing.assert_close(alpha2, alpha, rtol=0, atol=1e-6)
    _assert_grads_close(grads2, grads)


# --------------------------------------------------------------------------------------------
# renderer gradients vs central finite differences
# --------------------------------------------------------------------------------------------

def _tiny_scene():
    """Four Gaussians, opacities 0.5..0.8, SH degree 1, none near the 1/255 / 0.99 thresholds."""
    cam = make_camera(width=24, height=20, fx=24.0, fy=25.0)
    pc = [[-0.35, -0.2, 3.0], [0.3, 0.1, 3.5], [0.05, 0.3, 4.2], [0.2, -0.25, 2.6]]
    q = torch.tensor([[0.9, 0.1, -0.3, 0.2], [0.5, 0.5, 0.1, -0.4], [1.0, 0.0, 0.2, 0.1], [0.3, -0.8, 0.2, 0.4]],
                     dtype=F64)
    g = torch.Generator().manual_seed(5)
    sh = torch.randn(4, 4, 3, generator=g, dtype=F64) * 0.15
    sh[:, 0] = torch.tensor([[0.8, 0.2, -0.5], [-0.3, 0.9, 0.1], [0.1, -0.2, 0.7], [0.5, 0.5, -0.6]], dtype=F64)
    m = GaussianModel(
        means=cam_to_world(cam, pc),
        quats=q / q.norm(dim=1, keepdim=True),
        log_scales=torch.tensor([[-2.0, -1.6, -1.8], [-1.7, -2.1, -1.9], [-1.5, -1.8, -1.6], [-2.2, -1.9, -2.0]],
                                dtype=F64),
        opacity_logits=torch.tensor([0.0, 1.0, 1.4, 0.5], dtype=F64),
        sh=sh,
    )
    return cam, m


def _loss_fn(cam, backend, seed=7):
    g = torch.Generator().manual_seed(seed)
    w_rgb = torch.randn(cam.height, cam.width, 3, generator=g, dtype=F64)
    w_d = torch.randn(cam.height, cam.width, generator=g, dtype=F64)
    w_a = torch.randn(cam.height, cam.width, generator=g, dtype=F64)

    def loss(model):
        out = render(model, cam, backend=backend, background=(0.3, 0.2, 0.1))
        return (w_rgb * out.rgb).sum() + 0.2 * (w_d * out.depth_accumulated).sum() + (w_a * out.alpha).sum()

    return loss


def test_tiny_scene_avoids_thresholds():
    cam, m = _tiny_scene()
    p = _project(m, cam)
    assert len(p.index) == 4 and (p.radii > 0).all()
    mm, cn, o = p.means2d.detach().numpy(), p.conics.detach().numpy(), p.opacities.detach().numpy()
    jj, ii = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    dx, dy = jj.reshape(-1, 1) - mm[:, 0], ii.reshape(-1, 1) - mm[:, 1]
    raw = o * np.exp(-(0.5 * (cn[:, 0] * dx * dx + cn[:, 2] * dy * dy) + cn[:, 1] * dx * dy))
    # no pixel near the 1/255 cut: a 1e-6 step moves alpha by far less than 1e-4 relative
    assert np.abs(raw / ALPHA_MIN - 1).min() > 1e-4
    assert raw.max() < 0.9  # far from the 0.99 clamp
    assert (p.colors > 0.05).all()  # far from the colour clamp at 0
    assert (np.prod(1 - np.where(raw >= ALPHA_MIN, raw, 0), axis=1) > 1e-2).all()  # far from the stop


def _central_difference(f, x, idx, h=1e-6):
    xp, xm = x.clone(), x.clone()
    xp[idx] += h
    xm[idx] -= h
    return (f(xp) - f(xm)) / (2 * h)


@pytest.mark.parametrize("backend", ["dense", "torch"] + (["numba"] if HAVE_NUMBA else []))
def test_render_gradients_vs_finite_differences(backend):
    cam, m = _tiny_scene()
    loss = _loss_fn(cam, backend)
    leaves = {k: v.clone().requires_grad_(True) for k, v in m.tensors().items()}
    grads = dict(zip(KEYS, torch.autograd.grad(loss(GaussianModel(**leaves)), [leaves[k] for k in KEYS])))
    checks = {
        "means": [(0, 0), (0, 2), (1, 1), (2, 0), (3, 2)],
        "log_scales": [(0, 1), (1, 0), (2, 2), (3, 0)],
        "quats": [(0, 1), (1, 3), (3, 0)],
        "opacity_logits": [(0,), (2,), (3,)],
        "sh": [(0, 0, 0), (1, 0, 2), (2, 1, 0), (3, 2, 1), (1, 3, 2)],
    }
    with torch.no_grad():
        for k, idxs in checks.items():
            for idx in idxs:
                fd = _central_difference(lambda x: float(loss(m.replace(**{k: x}))), m.tensors()[k], idx)
                an = float(grads[k][idx])
                assert abs(fd) > 1e-6, (k, idx)  # a check that tests something
                assert abs(an - fd) <= 1e-5 * abs(fd) + 1e-9, (k, idx, an, fd)


@pytest.mark.parametrize("backend", ["dense", "torch"])
@pytest.mark.parametrize("rv", [[0.0, 0.0, 0.0], [0.02, -0.03, 0.01]])
def test_render_gradients_wrt_sim3(backend, rv):
    cam, m = _tiny_scene()
    loss = _loss_fn(cam, backend, seed=8)
    # a pivot at the scene centre so scale and rotation have photometric leverage
    c = m.means.mean(0)
    pivot, unpivot = Sim3(1.0, torch.eye(3), -c), Sim3(1.0, torch.eye(3), c)

    def f(x):
        T = unpivot @ Sim3.from_params(x[0], x[1:4], x[4:]) @ pivot
        return loss(transform_model(m, T))

    x0 = torch.tensor([0.03, *rv, 0.01, -0.02, 0.015], dtype=F64)
    x = x0.clone().requires_grad_(True)
    g, = torch.autograd.grad(f(x), x)
    with torch.no_grad():
        for i in range(7):
            fd = _central_difference(lambda y: float(f(y)), x0, i)
            assert abs(fd) > 1e-4, i
            assert abs(float(g[i]) - fd) <= 1e-5 * abs(fd) + 1e-9, (i, float(g[i]), fd)


# --------------------------------------------------------------------------------------------
# the numba projection fast path (no autograd) against the torch path, float32
# --------------------------------------------------------------------------------------------

@needs_numba
@pytest.mark.parametrize("seed", [0, 1])
def test_projection_fast_path_matches_torch_path_to_float32_rounding(seed):
    """project() without autograd (numba kernel) and with it (torch ops) on the same float32 model.

    They are NOT bitwise equal on every CPU: torch/MKL's small products and sums are fused or ordered
    differently per instruction set (measured on an AMD EPYC: 1-2 ulp in means2d and depths, ~4 ulp in
    the conics). Bound: each path is a float32 evaluation of the same ~30-operation expressions, so
    each lies within C * kappa * eps32 * max|v| of the float64 evaluation on the same inputs, with
    kappa the condition number of the 2x2 determinant the conics divide by (1 for the other outputs)
    and C = 64 (measured <= 6 on this scene; a relative error of 1e-4, a real bug, is ~1700 eps).
    The integer outputs (culling index, ceil'd radii) must agree exactly where no value lies within
    rounding of its decision boundary, which the scene is checked for."""
    from photoreg.rendering import projection

    eps32 = 2.0 ** -24
    cam = make_camera(width=64, height=48)
    m64 = random_scene(cam, 600, 3, seed=seed, fill=1.3)  # some centres outside the image: culling acts
    m = GaussianModel(**{k: v.float() for k, v in m64.tensors().items()})
    assert len(m) >= projection.FAST_PATH_MIN
    with torch.no_grad():
        assert projection._fast_path_ok(*(getattr(m, k) for k in KEYS))
        fast = _project(m, cam)
    torch_ = _project(GaussianModel(**{k: v.clone().requires_grad_(True) for k, v in m.tensors().items()}), cam)
    oracle = _project(GaussianModel(**{k: v.double().requires_grad_(True) for k, v in m.tensors().items()}), cam)
    assert 0 < len(oracle.index) < len(m)

    # decisions: far from their thresholds in float64, so both float32 paths take the same ones
    with torch.no_grad():
        cn = oracle.conics.detach()  # (a, b, c) / det of the 2D covariance [[a, b], [b, c]]
        idet = cn[:, 0] * cn[:, 2] - cn[:, 1] ** 2
        a, c, det = cn[:, 2] / idet, cn[:, 0] / idet, 1.0 / idet
        mid = 0.5 * (a + c)
        r3 = 3.0 * torch.sqrt(mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1)))
        assert float((r3 - torch.round(r3)).abs().min()) > 1e-4  # ceil(r3): r3 is ~10, rounding ~1e-6
        m2d, rad = oracle.means2d.detach(), oracle.radii
        gap = torch.stack([m2d[:, 0] + rad, m2d[:, 0] - rad - cam.width, m2d[:, 1] + rad, m2d[:, 1] - rad - cam.height], 1)
        assert float(gap.abs().min()) > 1e-3  # the on-screen test of each footprint
        pc = m.means.double() @ cam.R.T + cam.t
        u = cam.fx * pc[:, 0] / pc[:, 2] + cam.cx
        v = cam.fy * pc[:, 1] / pc[:, 2] + cam.cy
        mw, mh = 0.15 * cam.width, 0.15 * cam.height
        edge = torch.stack([u + mw, cam.width + mw - u, v + mh, cam.height + mh - v], 1).abs().min(1).values
        assert float(edge.min()) > 1e-3  # the cull's u/v tests (float32 rounding of u, v: ~1e-5 px)
    for p in (fast, torch_):
        assert torch.equal(p.index, oracle.index)
        assert torch.equal(p.radii, oracle.radii.to(p.radii.dtype))

    cn = oracle.conics.detach()
    kappa = ((cn[:, 0] * cn[:, 2]).abs() + cn[:, 1] ** 2) / (cn[:, 0] * cn[:, 2] - cn[:, 1] ** 2).abs()
    for name, k in (("means2d", 1.0), ("conics", float(kappa.max())), ("colors", 1.0), ("depths", 1.0),
                    ("opacities", 1.0)):
        want = getattr(oracle, name).detach()
        bound = 64 * k * eps32 * float(want.abs().max())
        for path, p in (("fast", fast), ("torch", torch_)):
            got = getattr(p, name).detach()
            assert got.dtype == torch.float32, (path, name)
            err = float((got.double() - want).abs().max())
            assert err <= bound, (path, name, err / (eps32 * float(want.abs().max())))
