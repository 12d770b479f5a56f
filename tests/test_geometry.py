"""Rotation utilities and Sim(3) algebra / estimation, checked against independent oracles.

Oracles: scipy.spatial.transform.Rotation for rotations, plain 4x4 homogeneous matrix algebra for
Sim(3), numerical differentiation (torch.autograd.gradcheck) for gradients.
"""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from photoreg.geometry.rotation import (
    matrix_to_quat,
    matrix_to_rotvec,
    quat_multiply,
    quat_to_matrix,
    rotation_angle,
    rotvec_to_matrix,
)
from photoreg.geometry.sim3 import Sim3, ransac_sim3, umeyama

F64 = torch.float64


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _test_rotvecs():
    """Random rotation vectors plus the awkward angles: 0, tiny, around the Taylor switch, near pi, pi."""
    rng = np.random.default_rng(1)
    axes = [_unit(a) for a in rng.normal(size=(6, 3))] + [np.array([1.0, 0, 0]), np.array([0, 0, 1.0])]
    out = [np.zeros(3)]
    for ax in axes:
        for ang in (1e-12, 1e-8, 9.99e-5, 1.0001e-4, 1e-3, 0.7, 2.0, math.pi - 1e-3, math.pi - 1e-7):
            out.append(ang * ax)
    out += list(rng.uniform(-1.8, 1.8, size=(20, 3)))
    return np.array(out)


ROTVECS = _test_rotvecs()


def _assert_same_rotvec(got, want, atol):
    """Rotation vectors agree; at exactly pi, v and -v are the same rotation."""
    got, want = np.asarray(got), np.asarray(want)
    for g, w in zip(got, want):
        if abs(np.linalg.norm(w) - math.pi) < 1e-9:
            assert min(np.abs(g - w).max(), np.abs(g + w).max()) < atol
        else:
            np.testing.assert_allclose(g, w, rtol=0, atol=atol)


# --------------------------------------------------------------------------------------------
# rotations vs scipy
# --------------------------------------------------------------------------------------------

def test_rotvec_to_matrix_matches_scipy():
    got = rotvec_to_matrix(torch.tensor(ROTVECS)).numpy()
    want = Rotation.from_rotvec(ROTVECS).as_matrix()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)


def test_rotvec_to_matrix_exactly_pi():
    for ax in ([1.0, 0, 0], [0, 1.0, 0], _unit([1, 2, -0.5])):
        rv = math.pi * np.asarray(ax)
        got = rotvec_to_matrix(torch.tensor(rv)).numpy()
        np.testing.assert_allclose(got, Rotation.from_rotvec(rv).as_matrix(), rtol=0, atol=1e-13)


def test_matrix_to_rotvec_matches_scipy():
    mats = Rotation.from_rotvec(ROTVECS).as_matrix()
    got = matrix_to_rotvec(torch.tensor(mats)).numpy()
    want = Rotation.from_matrix(mats).as_rotvec()
    # near pi the rotation vector is ill-conditioned in the matrix (d angle ~ d R / sin), hence 1e-7
    _assert_same_rotvec(got, want, atol=1e-7)
    # small angles: relative accuracy, not just absolute (the angle itself must be right)
    small = np.linalg.norm(ROTVECS, axis=1) < 1e-2
    np.testing.assert_allclose(got[small], ROTVECS[small], rtol=1e-6, atol=1e-300)


def test_matrix_to_rotvec_exact_pi_and_diagonal_flips():
    mats = np.stack([np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]),
                     Rotation.from_rotvec(math.pi * _unit([1, 2, -0.5])).as_matrix()])
    got = matrix_to_rotvec(torch.tensor(mats)).numpy()
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), math.pi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), mats, rtol=0, atol=1e-12)


def test_rotvec_matrix_round_trip():
    R = rotvec_to_matrix(torch.tensor(ROTVECS))
    back = matrix_to_rotvec(R)
    np.testing.assert_allclose(rotvec_to_matrix(back).numpy(), R.numpy(), rtol=0, atol=1e-13)
    far = np.linalg.norm(ROTVECS, axis=1) < math.pi - 1e-2
    np.testing.assert_allclose(back.numpy()[far], ROTVECS[far], rtol=1e-9, atol=1e-15)


def test_rotation_angle():
    ang = rotation_angle(rotvec_to_matrix(torch.tensor(ROTVECS))).numpy()
    np.testing.assert_allclose(ang, Rotation.from_rotvec(ROTVECS).magnitude(), rtol=1e-6, atol=1e-7)


def test_quat_to_matrix_matches_scipy_unnormalised():
    rng = np.random.default_rng(2)
    q = rng.normal(size=(50, 4)) * rng.uniform(0.1, 10, size=(50, 1))  # not unit: must be normalised
    got = quat_to_matrix(torch.tensor(q)).numpy()
    want = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)


def test_matrix_to_quat_matches_scipy():
    mats = Rotation.from_rotvec(ROTVECS).as_matrix()
    got = matrix_to_quat(torch.tensor(mats)).numpy()
    want = Rotation.from_matrix(mats).as_quat(scalar_first=True, canonical=True)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, rtol=0, atol=1e-14)
    assert (got[:, 0] >= 0).all()
    # up to sign (at exactly w = 0 both signs are canonical for some convention)
    sign = np.sign((got * want).sum(1))[:, None]
    np.testing.assert_allclose(got, sign * want, rtol=0, atol=1e-12)
    # and it is a true inverse of quat_to_matrix
    np.testing.assert_allclose(quat_to_matrix(torch.tensor(got)).numpy(), mats, rtol=0, atol=1e-13)


def test_matrix_to_quat_all_shepperd_branches():
    # 180 degree turns about each axis force each of the four branches (largest diagonal term)
    mats = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])])
    mats = np.concatenate([mats, Rotation.from_rotvec(
        (math.pi - 1e-3) * np.stack([_unit([1, 0.1, 0.2]), _unit([0.1, 1, 0.2]), _unit([0.1, 0.2, 1])])).as_matrix()])
    got = matrix_to_quat(torch.tensor(mats))
    np.testing.assert_allclose(quat_to_matrix(got).numpy(), mats, rtol=0, atol=1e-12)


def test_quat_multiply_is_matrix_product():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(40, 4)), rng.normal(size=(40, 4))
    ab = quat_multiply(torch.tensor(a), torch.tensor(b))
    # norm is multiplicative, and the rotation of a*b is R(a) R(b) (b first, then a)
    np.testing.assert_allclose(ab.norm(dim=1).numpy(), np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), rtol=1e-13)
    want = quat_to_matrix(torch.tensor(a)) @ quat_to_matrix(torch.tensor(b))
    np.testing.assert_allclose(quat_to_matrix(ab).numpy(), want.numpy(), rtol=0, atol=1e-13)
    # against scipy's composition
    sc = (Rotation.from_quat(a, scalar_first=True) * Rotation.from_quat(b, scalar_first=True)).as_quat(scalar_first=True)
    un = ab.numpy() / np.linalg.norm(ab.numpy(), axis=1, keepdims=True)
    sign = np.sign((un * sc).sum(1))[:, None]
    np.testing.assert_allclose(un, sign * sc, rtol=0, atol=1e-13)


def test_quat_multiply_broadcasts_and_identity():
    q = torch.randn(7, 4, dtype=F64, generator=torch.Generator().manual_seed(0))
    e = torch.tensor([1.0, 0, 0, 0], dtype=F64)
    torch.testing.assert_close(quat_multiply(e.expand_as(q), q), q, rtol=0, atol=0)
    torch.testing.assert_close(quat_multiply(q, e.expand_as(q)), q, rtol=0, atol=0)


@pytest.mark.parametrize("rv", [[0.0, 0.0, 0.0], [1e-9, -2e-9, 0.5e-9], [1e-4, 0.0, 0.0], [0.3, -1.2, 0.8],
                                [0.0, 0.0, math.pi - 1e-4]])
def test_rotvec_to_matrix_gradcheck(rv):
    x = torch.tensor(rv, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(rotvec_to_matrix, (x,), eps=1e-6, atol=1e-8, rtol=1e-6)
    assert torch.autograd.gradgradcheck(rotvec_to_matrix, (x,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_rotvec_to_matrix_gradient_at_zero_is_skew():
    # d/dw (R(w) v) at w = 0 is -[v]_x  (R ~ I + [w]_x)
    v = torch.tensor([0.3, -1.1, 2.0], dtype=F64)
    J = torch.autograd.functional.jacobian(lambda w: rotvec_to_matrix(w) @ v, torch.zeros(3, dtype=F64))
    want = -torch.tensor([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]], dtype=F64)
    torch.testing.assert_close(J, want, rtol=0, atol=1e-15)


# --------------------------------------------------------------------------------------------
# Sim(3) algebra vs 4x4 matrices
# --------------------------------------------------------------------------------------------

def _random_sim3(rng, scale=None):
    s = float(np.exp(rng.uniform(-1.6, 1.6))) if scale is None else scale
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(size=3) * 3
    return Sim3(torch.tensor(s, dtype=F64), torch.tensor(R), torch.tensor(t)), s, R, t


def _homog(s, R, t):
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


def test_sim3_matrix_compose_inverse_apply():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(30, 3)) * 4
    for _ in range(5):
        A, sa, Ra, ta = _random_sim3(rng)
        B, sb, Rb, tb = _random_sim3(rng)
        MA, MB = _homog(sa, Ra, ta), _homog(sb, Rb, tb)
        np.testing.assert_allclose(A.matrix().numpy(), MA, rtol=0, atol=1e-14)
        np.testing.assert_allclose((A @ B).matrix().numpy(), MA @ MB, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(A.inverse().matrix().numpy(), np.linalg.inv(MA), rtol=1e-12, atol=1e-12)
        ph = np.c_[pts, np.ones(len(pts))]
        np.testing.assert_allclose(A.apply(torch.tensor(pts)).numpy(), (ph @ MA.T)[:, :3], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose((A @ B).apply(torch.tensor(pts)).numpy(),
                                   A.apply(B.apply(torch.tensor(pts))).numpy(), rtol=1e-12, atol=1e-11)
        ident = (A @ A.inverse()).matrix().numpy()
        np.testing.assert_allclose(ident, np.eye(4), rtol=0, atol=1e-12)
        # composition is associative
        C, *_ = _random_sim3(rng)
        np.testing.assert_allclose(((A @ B) @ C).matrix().numpy(), (A @ (B @ C)).matrix().numpy(), rtol=0, atol=1e-11)


def test_sim3_identity_and_dtype():
    I = Sim3.identity()
    np.testing.assert_array_equal(I.matrix().numpy(), np.eye(4))
    p32 = torch.randn(5, 3)
    out = I.apply(p32)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, p32)
    S = Sim3(2.0, np.eye(3), [1.0, 2.0, 3.0])  # non-tensor inputs become float64 tensors
    assert S.scale.dtype == S.R.dtype == S.t.dtype == F64
    with pytest.raises(ValueError):
        Sim3(torch.tensor(1.0, dtype=F64), torch.eye(4, dtype=F64), torch.zeros(3, dtype=F64))


def test_from_params_matches_scipy():
    rng = np.random.default_rng(5)
    for _ in range(4):
        ls, rv, t = rng.normal(), rng.normal(size=3), rng.normal(size=3)
        S = Sim3.from_params(torch.tensor(ls, dtype=F64), torch.tensor(rv), torch.tensor(t))
        np.testing.assert_allclose(S.matrix().numpy(), _homog(math.exp(ls), Rotation.from_rotvec(rv).as_matrix(), t),
                                   rtol=0, atol=1e-13)
        ls2, rv2, t2 = S.params()
        np.testing.assert_allclose([float(ls2)], [ls], rtol=0, atol=1e-14)
        np.testing.assert_allclose(Rotation.from_rotvec(rv2.numpy()).as_matrix(), Rotation.from_rotvec(rv).as_matrix(),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(t2.numpy(), t, rtol=0, atol=0)


def test_from_matrix_round_trip():
    rng = np.random.default_rng(6)
    for scale in (0.2, 1.0, 5.0, 1e-3, 1e3):
        A, s, R, t = _random_sim3(rng, scale=scale)
        B = Sim3.from_matrix(_homog(s, R, t))
        np.testing.assert_allclose(float(B.scale), s, rtol=1e-12)
        np.testing.assert_allclose(B.R.numpy(), R, rtol=0, atol=1e-12)
        np.testing.assert_allclose(B.t.numpy(), t, rtol=0, atol=0)
        np.testing.assert_allclose(np.linalg.det(B.R.numpy()), 1.0, rtol=0, atol=1e-13)
    # torch input and a slightly noisy rotation (within tol) are accepted and projected to SO(3)
    M = _homog(2.0, Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix() + 1e-7, [1, 2, 3])
    B = Sim3.from_matrix(torch.tensor(M))
    np.testing.assert_allclose(B.R.numpy().T @ B.R.numpy(), np.eye(3), rtol=0, atol=1e-14)


@pytest.mark.parametrize("case", ["shear", "reflection", "last_row", "nan", "inf", "anisotropic", "zero",
                                  "shape", "projective"])
def test_from_matrix_rejects_non_similarity(case):
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    M = _homog(1.5, R, [0.5, -1.0, 2.0])
    if case == "shear":
        Sh = np.eye(4)
        Sh[0, 1] = 0.3
        M = M @ Sh
    elif case == "reflection":
        M[:3, :3] = M[:3, :3] @ np.diag([1.0, 1.0, -1.0])
    elif case == "last_row":
        M[3, 3] = 2.0
    elif case == "projective":
        M[3, :3] = [0.0, 0.1, 0.0]
    elif case == "nan":
        M[1, 2] = np.nan
    elif case == "inf":
        M[0, 3] = np.inf
    elif case == "anisotropic":
        M[:3, :3] = M[:3, :3] @ np.diag([1.0, 1.0, 1.1])
    elif case == "zero":
        M[:3, :3] = 0.0
    elif case == "shape":
        M = M[:3]
    with pytest.raises(ValueError):
        Sim3.from_matrix(M)


def test_apply_to_camera_matches_matrix_algebra():
    from photoreg.camera import Camera

    rng = np.random.default_rng(7)
    Rc = Rotation.random(random_state=rng).as_matrix()
    cam = Camera(R=torch.tensor(Rc), t=torch.tensor(rng.normal(size=3)), fx=50, fy=55, cx=20, cy=18,
                 width=40, height=36)
    pts = torch.tensor(rng.normal(size=(20, 3)))
    for scale in (0.2, 5.0, 1.3):
        T, s, R, t = _random_sim3(rng, scale=scale)
        cam2 = T.apply_to_camera(cam)
        # world-to-camera of the new camera composed with T is the old one followed by a scaling by s
        lhs = cam2.world_to_camera.numpy() @ _homog(s, R, t)
        rhs = np.diag([s, s, s, 1.0]) @ cam.world_to_camera.numpy()
        np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-11)
        np.testing.assert_allclose(np.linalg.det(cam2.R.numpy()), 1.0, rtol=0, atol=1e-12)
        # so pixels are identical and depths scale by s
        uv, z = cam.project(pts)
        uv2, z2 = cam2.project(T.apply(pts))
        np.testing.assert_allclose(uv2.numpy(), uv.numpy(), rtol=1e-11, atol=1e-9)
        np.testing.assert_allclose(z2.numpy(), s * z.numpy(), rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(cam2.center.numpy(), T.apply(cam.center[None])[0].numpy(), rtol=0, atol=1e-11)
        assert (cam2.fx, cam2.fy, cam2.cx, cam2.cy, cam2.width, cam2.height) == (50, 55, 20, 18, 40, 36)


# --------------------------------------------------------------------------------------------
# estimation
# --------------------------------------------------------------------------------------------

def _assert_sim3_close(A, s, R, t, atol):
    np.testing.assert_allclose(float(A.scale), s, rtol=atol)
    np.testing.assert_allclose(A.R.numpy(), R, rtol=0, atol=atol)
    np.testing.assert_allclose(A.t.numpy(), t, rtol=0, atol=atol * max(1.0, np.abs(t).max()))


@pytest.mark.parametrize("scale", [0.2, 1.0, 5.0])
def test_umeyama_recovers_exact_sim3(scale):
    rng = np.random.default_rng(8)
    T, s, R, t = _random_sim3(rng, scale=scale)
    src = rng.normal(size=(50, 3)) * 2 + rng.normal(size=3)
    dst = s * src @ R.T + t
    _assert_sim3_close(umeyama(torch.tensor(src), torch.tensor(dst)), s, R, t, 1e-9)
    # minimal case: 3 points
    _assert_sim3_close(umeyama(torch.tensor(src[:3]), torch.tensor(dst[:3])), s, R, t, 1e-9)


def test_umeyama_coplanar_points_no_reflection():
    # planar data: the covariance has rank 2, and a naive SVD solution can be a reflection
    rng = np.random.default_rng(9)
    for _ in range(5):
        T, s, R, t = _random_sim3(rng)
        src = np.c_[rng.normal(size=(20, 2)), np.zeros(20)]
        dst = s * src @ R.T + t
        A = umeyama(torch.tensor(src), torch.tensor(dst))
        _assert_sim3_close(A, s, R, t, 1e-9)
        assert np.linalg.det(A.R.numpy()) > 0


def test_umeyama_without_scale():
    rng = np.random.default_rng(10)
    T, s, R, t = _random_sim3(rng, scale=1.0)
    src = rng.normal(size=(30, 3))
    dst = src @ R.T + t
    _assert_sim3_close(umeyama(torch.tensor(src), torch.tensor(dst), with_scale=False), 1.0, R, t, 1e-9)
    # with_scale=False on scaled data keeps scale 1
    A = umeyama(torch.tensor(src), torch.tensor(3 * dst), with_scale=False)
    assert float(A.scale) == 1.0


def test_umeyama_weighted_equals_duplicated():
    rng = np.random.default_rng(11)
    T, s, R, t = _random_sim3(rng)
    src = rng.normal(size=(25, 3))
    dst = s * src @ R.T + t + rng.normal(size=(25, 3)) * 0.2  # noisy, so weights matter
    w = rng.integers(1, 5, size=25)
    w[3] = 0  # weight 0 = point left out
    weighted = umeyama(torch.tensor(src), torch.tensor(dst), torch.tensor(w, dtype=F64))
    rep = np.repeat(np.arange(25), w)
    dup = umeyama(torch.tensor(src[rep]), torch.tensor(dst[rep]))
    np.testing.assert_allclose(weighted.matrix().numpy(), dup.matrix().numpy(), rtol=1e-10, atol=1e-10)
    # and the weights really matter here
    plain = umeyama(torch.tensor(src), torch.tensor(dst))
    assert np.abs(plain.matrix().numpy() - weighted.matrix().numpy()).max() > 1e-4


def test_umeyama_is_least_squares_optimum():
    # perturbing the returned parameters can only increase the squared error
    rng = np.random.default_rng(12)
    T, s, R, t = _random_sim3(rng)
    src = rng.normal(size=(40, 3))
    dst = s * src @ R.T + t + rng.normal(size=(40, 3)) * 0.3
    A = umeyama(torch.tensor(src), torch.tensor(dst))
    ls, rv, tt = A.params()
    p0 = torch.cat([ls[None], rv, tt]).detach()

    def err(p):
        S = Sim3.from_params(p[0], p[1:4], p[4:])
        return ((S.apply(torch.tensor(src)) - torch.tensor(dst)) ** 2).sum()

    p = p0.clone().requires_grad_(True)
    g, = torch.autograd.grad(err(p), p)
    assert g.abs().max() < 1e-8


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError):
        umeyama(torch.zeros(2, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError):
        umeyama(torch.zeros(5, 3), torch.zeros(6, 3))


def test_ransac_sim3_half_outliers():
    rng = np.random.default_rng(13)
    T, s, R, t = _random_sim3(rng, scale=2.5)
    n = 200
    src = rng.uniform(-3, 3, size=(n, 3))
    dst = s * src @ R.T + t + rng.normal(size=(n, 3)) * 1e-3
    out = rng.permutation(n)[: n // 2]
    dst[out] = rng.uniform(-15, 15, size=(len(out), 3)) + t  # gross outliers
    truth = np.ones(n, dtype=bool)
    truth[out] = False
    # outliers that by chance land within the threshold count as inliers; exclude them from the truth
    thr = 0.05
    close = np.linalg.norm(s * src @ R.T + t - dst, axis=1) < thr
    model, mask = ransac_sim3(torch.tensor(src), torch.tensor(dst), thr, seed=0)
    assert model is not None
    mask = mask.numpy()
    assert mask.dtype == bool and mask.shape == (n,)
    assert mask[truth].all()
    assert not mask[~close].any()
    np.testing.assert_allclose(float(model.scale), s, rtol=1e-3)
    assert Rotation.from_matrix(model.R.numpy().T @ R).magnitude() < 1e-3
    np.testing.assert_allclose(model.t.numpy(), t, rtol=0, atol=1e-2)


def test_ransac_sim3_noiseless_inliers_exact_and_reproducible():
    rng = np.random.default_rng(14)
    T, s, R, t = _random_sim3(rng, scale=0.3)
    n = 120
    src = rng.normal(size=(n, 3))
    dst = s * src @ R.T + t
    out = rng.permutation(n)[: n // 2]
    dst[out] += rng.normal(size=(len(out), 3)) * 2 + 1.0
    a, ma = ransac_sim3(torch.tensor(src), torch.tensor(dst), 0.01, seed=3, iterations=500)
    b, mb = ransac_sim3(torch.tensor(src), torch.tensor(dst), 0.01, seed=3, iterations=500)
    _assert_sim3_close(a, s, R, t, 1e-9)
    assert torch.equal(ma, mb) and torch.equal(a.matrix(), b.matrix())


def test_ransac_sim3_gives_up():
    rng = np.random.default_rng(15)
    src, dst = rng.normal(size=(40, 3)), rng.normal(size=(40, 3)) * 10
    model, mask = ransac_sim3(torch.tensor(src), torch.tensor(dst), 1e-3, iterations=200, min_inliers=6)
    assert model is None and mask.shape == (40,)
    model, mask = ransac_sim3(torch.tensor(src[:2]), torch.tensor(dst[:2]), 1.0)
    assert model is None and not mask.any()


# --------------------------------------------------------------------------------------------
# gradients
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("rv", [[0.0, 0.0, 0.0], [1e-4, 0.0, 0.0], [0.4, -0.3, 1.1], [0.0, 3.0, 0.0]])
def test_from_params_apply_gradcheck(rv):
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(6, 3, dtype=F64, generator=g)
    ls = torch.tensor(0.3, dtype=F64, requires_grad=True)
    rvec = torch.tensor(rv, dtype=F64, requires_grad=True)
    t = torch.tensor([0.5, -1.0, 2.0], dtype=F64, requires_grad=True)
    p = pts.clone().requires_grad_(True)

    def f(ls, rvec, t, p):
        return Sim3.from_params(ls, rvec, t).apply(p)

    assert torch.autograd.gradcheck(f, (ls, rvec, t, p), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_compose_inverse_gradcheck():
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(5, 3, dtype=F64, generator=g)
    x = torch.tensor([0.2, 0.0, 0.0, 0.0, 1.0, -0.5, 0.3], dtype=F64, requires_grad=True)
    B = Sim3.from_params(-0.4, torch.tensor([0.3, 0.1, -0.2]), torch.tensor([0.0, 1.0, 0.0]))

    def f(x):
        A = Sim3.from_params(x[0], x[1:4], x[4:])
        return (A @ B).inverse().apply(pts)

    assert torch.autograd.gradcheck(f, (x,), eps=1e-6, atol=1e-8, rtol=1e-6)
