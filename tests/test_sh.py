import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from scipy.special import sph_harm_y

from photoreg.geometry.sh import eval_sh, rotate_sh, sh_basis, sh_degree, sh_rotation_matrices


def _dirs(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (d / d.norm(dim=-1, keepdim=True)).to(dtype)


def _rotations():
    """Seeded random rotations plus the awkward ones: identity, near-identity, 180 degrees."""
    mats = list(Rotation.random(4, random_state=0).as_matrix())
    mats.append(np.eye(3))
    mats.append(Rotation.from_rotvec([1e-4, -2e-4, 5e-5]).as_matrix())
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    mats.append(Rotation.from_rotvec(math.pi * axis).as_matrix())
    mats.append(np.diag([-1.0, -1.0, 1.0]))  # 180 degrees about z, exactly
    return [torch.tensor(m, dtype=torch.float64) for m in mats]


def _rodrigues(w):
    theta = w.norm()
    k = w / theta
    K = torch.zeros(3, 3, dtype=w.dtype)
    K[0, 1], K[0, 2], K[1, 2] = -k[2], k[1], -k[0]
    K = K - K.T
    return torch.eye(3, dtype=w.dtype) + torch.sin(theta) * K + (1 - torch.cos(theta)) * K @ K


def _real_sh_scipy(l, m, dirs):
    """Standard real SH (no Condon-Shortley phase, e.g. Y_1^{-1} ~ +y) from scipy's complex Y."""
    d = dirs.numpy().astype(np.float64)
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    Y = sph_harm_y(l, abs(m), theta, phi)
    if m > 0:
        return math.sqrt(2) * (-1) ** m * Y.real
    if m < 0:
        return math.sqrt(2) * (-1) ** m * Y.imag
    return Y.real


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-11)])
@pytest.mark.parametrize("degree", [1, 2, 3])
def test_rotated_field_matches_oracle(degree, dtype, tol):
    K = (degree + 1) ** 2
    g = torch.Generator().manual_seed(degree)
    dirs = _dirs(1000, seed=10 + degree, dtype=dtype)
    sh = torch.randn(1, K, 3, generator=g, dtype=torch.float64).to(dtype).expand(1000, K, 3)
    for R in _rotations():
        R = R.to(dtype)
        lhs = eval_sh(rotate_sh(sh, R), dirs)          # c'(d)
        rhs = eval_sh(sh, dirs @ R)                    # c(R^T d): rows of dirs @ R are R^T d
        assert lhs.dtype == dtype
        torch.testing.assert_close(lhs, rhs, atol=tol, rtol=0)


def test_basis_matches_scipy_real_sh():
    # 3DGS basis function k = l^2 + l + m is (-1)^m times the standard real SH Y_l^m
    # (it keeps the Condon-Shortley phase), e.g. degree 1 is C1 * (-y, z, -x).
    dirs = _dirs(500, seed=3)
    ours = sh_basis(dirs, 3).numpy()
    for l in range(4):
        for m in range(-l, l + 1):
            ref = (-1) ** m * _real_sh_scipy(l, m, dirs)
            np.testing.assert_allclose(ours[:, l * l + l + m], ref, atol=1e-6, rtol=0,
                                       err_msg=f"l={l} m={m}")


def test_eval_sh_is_basis_sum_any_channels_and_dtypes():
    dirs = _dirs(50, seed=4)
    g = torch.Generator().manual_seed(4)
    for K in (1, 4, 9, 16):
        sh = torch.randn(50, K, 5, generator=g, dtype=torch.float64)
        ref = np.einsum("nk,nkc->nc", sh_basis(dirs, sh_degree(K)).numpy(), sh.numpy())
        np.testing.assert_allclose(eval_sh(sh, dirs).numpy(), ref, atol=1e-12)
        out32 = eval_sh(sh.float(), dirs.float())
        assert out32.dtype == torch.float32 and out32.shape == (50, 5)
        np.testing.assert_allclose(out32.numpy(), ref, atol=1e-5)
    # degree 0: the DC term alone, no +0.5 offset
    sh = torch.randn(50, 1, 3, dtype=torch.float64)
    torch.testing.assert_close(eval_sh(sh, dirs), 0.28209479177387814 * sh[:, 0])
    with pytest.raises(ValueError):
        eval_sh(torch.zeros(2, 5, 3), _dirs(2, 0))


def test_d_matrices_orthogonal_homomorphic_identity():
    Rs = _rotations()
    for D in sh_rotation_matrices(torch.eye(3, dtype=torch.float64), 3):
        torch.testing.assert_close(D, torch.eye(D.shape[0], dtype=D.dtype), atol=1e-12, rtol=0)
    # Y(R^T d) = Y(d) D(R)  =>  Y((R1 R2)^T d) = Y(R1^T d) D(R2) = Y(d) D(R1) D(R2)
    for R1, R2 in zip(Rs, Rs[1:] + Rs[:1]):
        D1, D2, D12 = (sh_rotation_matrices(R, 3) for R in (R1, R2, R1 @ R2))
        for l, (a, b, ab) in enumerate(zip(D1, D2, D12), start=1):
            assert a.shape == (2 * l + 1, 2 * l + 1)
            torch.testing.assert_close(a @ a.T, torch.eye(2 * l + 1, dtype=a.dtype), atol=1e-12, rtol=0)
            torch.testing.assert_close(ab, a @ b, atol=1e-12, rtol=0)
    # degree 1 is the signed permutation (-y, z, -x) of R itself
    S = torch.tensor([[0, -1.0, 0], [0, 0, 1], [-1, 0, 0]], dtype=torch.float64)
    torch.testing.assert_close(sh_rotation_matrices(Rs[0], 1)[0], S @ Rs[0] @ S.T, atol=1e-12, rtol=0)
    # float32 R gives float32 D, still exact to 1e-6
    D32 = sh_rotation_matrices(Rs[0].float(), 3)
    for a, b in zip(D32, sh_rotation_matrices(Rs[0], 3)):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a.double(), b, atol=1e-6, rtol=0)


def test_rotate_sh_keeps_dc_and_validates():
    sh = torch.randn(4, 16, 3, dtype=torch.float64)
    out = rotate_sh(sh, _rotations()[0])
    assert out.shape == sh.shape
    torch.testing.assert_close(out[:, 0], sh[:, 0], atol=0, rtol=0)
    torch.testing.assert_close(rotate_sh(sh[:, :1], _rotations()[0]), sh[:, :1])
    with pytest.raises(ValueError):
        rotate_sh(torch.zeros(4, 10, 3), torch.eye(3))


def test_gradcheck_rotate_sh_wrt_rotvec_and_coeffs():
    w = torch.tensor([0.3, -0.7, 1.1], dtype=torch.float64, requires_grad=True)
    sh = torch.randn(3, 16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(7),
                     requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, sh: rotate_sh(sh, _rodrigues(w)), (w, sh))
    assert torch.autograd.gradcheck(lambda w: sh_rotation_matrices(_rodrigues(w), 3)[2], (w,))
