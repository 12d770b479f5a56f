"""Forward-mode compositor (render/jvp.py) against reverse-mode autograd through the dense reference."""

import numpy as np
import torch

from photoreg.rendering.jvp import composite_jvp
from photoreg.rendering.torch_backend import composite_dense


def _scene(n=40, w=37, h=29, seed=0):
    g = torch.Generator().manual_seed(seed)
    means2d = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w, h], dtype=torch.float64)
    s = 1.5 + 3 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    rho = 0.6 * (torch.rand(n, generator=g, dtype=torch.float64) - 0.5)
    a, c, b = s[:, 0] ** 2, s[:, 1] ** 2, rho * s[:, 0] * s[:, 1]
    det = a * c - b * b
    conics = torch.stack([c / det, -b / det, a / det], 1)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64)
    opac = 0.3 + 0.6 * torch.rand(n, generator=g, dtype=torch.float64)
    depths = 1 + 5 * torch.rand(n, generator=g, dtype=torch.float64)
    radii = torch.ceil(3 * s.max(1).values)
    return means2d, conics, colors, opac, depths, radii, w, h


def test_forward_matches_dense_and_tangents_match_autograd():
    means2d, conics, colors, opac, depths, radii, w, h = _scene()
    P = 3
    g = torch.Generator().manual_seed(1)
    tangents = [torch.randn(P, *x.shape, generator=g, dtype=torch.float64) for x in (means2d, conics, colors, depths)]
    tangents[1] = tangents[1] * 0.01  # keep conic perturbations small relative to the conics

    (rgb, dacc, alpha), (d_rgb, d_dacc, d_alpha) = composite_jvp(
        means2d.numpy(), conics.numpy(), colors.numpy(), opac.numpy(), depths.numpy(), radii.numpy(), w, h,
        *(t.numpy() for t in tangents))
    ref = composite_dense(means2d, conics, colors, opac, depths, radii, w, h)
    for ours, theirs in zip((rgb, dacc, alpha), ref):
        np.testing.assert_allclose(ours, theirs.numpy(), atol=1e-12)

    # reverse mode: the directional derivative along each tangent, for a few random output weightings
    def f(m, c, col, z):
        return composite_dense(m, c, col, opac, z, radii, w, h)

    for q in range(P):
        _, jvp_ref = torch.func.jvp(f, (means2d, conics, colors, depths), tuple(t[q] for t in tangents))
        np.testing.assert_allclose(d_rgb[q], jvp_ref[0].numpy(), atol=1e-9)
        np.testing.assert_allclose(d_dacc[q], jvp_ref[1].numpy(), atol=1e-9)
        np.testing.assert_allclose(d_alpha[q], jvp_ref[2].numpy(), atol=1e-9)


def test_tangents_match_finite_differences_and_early_stop():
    means2d, conics, colors, opac, depths, radii, w, h = _scene(n=120, seed=3)
    opac = torch.full_like(opac, 0.95)  # dense and opaque: the 1e-4 transmittance stop triggers
    ref = composite_dense(means2d, conics, colors, opac, depths, radii, w, h)
    assert float(ref[2].max()) > 0.999
    g = torch.Generator().manual_seed(4)
    dm = torch.randn(1, *means2d.shape, generator=g, dtype=torch.float64)
    zeros = [torch.zeros(1, *x.shape, dtype=torch.float64) for x in (conics, colors, depths)]
    (_, _, _), (d_rgb, _, _) = composite_jvp(means2d.numpy(), conics.numpy(), colors.numpy(), opac.numpy(),
                                              depths.numpy(), radii.numpy(), w, h, dm.numpy(), *(z.numpy() for z in zeros))
    e = 1e-6
    plus = composite_dense(means2d + e * dm[0], conics, colors, opac, depths, radii, w, h)[0]
    minus = composite_dense(means2d - e * dm[0], conics, colors, opac, depths, radii, w, h)[0]
    fd = ((plus - minus) / (2 * e)).numpy()
    # thresholds (1/255, 0.99, the stop) make a few pixels jump; everywhere else the two agree.
    # float64: central-difference error ~eps64 |f| / e + e^2 |f'''| ~ 1e-10 (measured: 90th percentile
    # 1.5e-10 for seeds 3, 7, 11), far below 1e-5. A pixel only jumps if a Gaussian lies within
    # ~e |dm| of a threshold; measured share of agreeing pixels 1.0 for those seeds, so 0.97 is a
    # margin of 3 % of the pixels, not a fitted value.
    close = np.abs(fd - d_rgb[0]) < 1e-5 * (1 + np.abs(fd))
    assert close.mean() > 0.97


def test_pixel_mask_computes_the_same_pixels_and_skips_the_rest():
    means2d, conics, colors, opac, depths, radii, w, h = _scene(n=60, seed=5)
    g = np.random.default_rng(6)
    tangents = [g.standard_normal((2, *x.shape)) for x in (means2d, conics, colors, depths)]
    tangents[1] *= 0.01
    args = (means2d.numpy(), conics.numpy(), colors.numpy(), opac.numpy(), depths.numpy(), radii.numpy(), w, h,
            *tangents)
    (rgb, dacc, alpha), (d_rgb, d_dacc, d_alpha) = composite_jvp(*args)
    mask = g.random((h, w)) < 0.4
    (rgb_m, dacc_m, alpha_m), (d_rgb_m, d_dacc_m, d_alpha_m) = composite_jvp(*args, pixel_mask=mask)
    assert alpha[mask].min() < 0.9 < alpha[mask].max()  # the scene has both sparse and covered pixels
    # exact by construction: each pixel is computed by the same code from the same inputs, masked or not
    for full, part in ((rgb, rgb_m), (dacc, dacc_m), (alpha, alpha_m)):
        np.testing.assert_array_equal(full[mask], part[mask])
    for full, part in ((d_rgb, d_rgb_m), (d_dacc, d_dacc_m), (d_alpha, d_alpha_m)):
        np.testing.assert_array_equal(full[:, mask], part[:, mask])
    assert np.all(alpha_m[~mask] == 0) and np.all(d_rgb_m[:, ~mask] == 0)


def test_pose_tangent_projection_matches_separate_projections():
    """project_pose_tangents (one pass, all poses) against project_covariances at each pose."""
    from photoreg.geometry.rotation import rotvec_to_matrix
    from photoreg.rendering.projection import _project_covariances_torch, covariances, project_pose_tangents

    g = torch.Generator().manual_seed(7)
    n = 300
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) + torch.tensor([0.0, 0.0, 6.0], dtype=torch.float64)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    cov = covariances(quats, 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64) - 2.0)
    sh = 0.3 * torch.randn(n, 16, 3, generator=g, dtype=torch.float64)
    intr = (120.0, 110.0, 64.0, 48.0, 128, 96)
    Rs = torch.stack([rotvec_to_matrix(0.05 * torch.randn(3, generator=g, dtype=torch.float64)) for _ in range(4)])
    ts = 0.1 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    zs = torch.tensor([1.0, 1.3, 0.8, 1.1], dtype=torch.float64)
    h = 1e-3
    base, tang = project_pose_tangents(means.numpy(), cov.numpy(), sh.numpy(), Rs.numpy(), ts.numpy(), zs.numpy(),
                                       intr, near=0.01, step=h)
    ref = [_project_covariances_torch(means, cov, sh, Rs[q], ts[q], intr, near=0.01) for q in range(4)]
    for ours, theirs in zip(base, ref[0]):
        np.testing.assert_allclose(ours, theirs.numpy(), rtol=1e-10, atol=1e-10)  # zs[0] = 1
    for q in range(1, 4):
        for k, (m_q, m_0) in enumerate(zip(ref[q][:4], ref[0][:4])):
            want = (m_q.numpy() * (zs[q].item() if k == 3 else 1.0) - m_0.numpy() * (zs[0].item() if k == 3 else 1.0)) / h
            np.testing.assert_allclose(tang[k][q - 1], want, rtol=1e-6, atol=1e-6)
