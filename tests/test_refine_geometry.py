"""refine.GeometryTerm: the point-to-plane residuals that hold the photometric refinement to the
models' surfaces. Its Jacobian against the closed form at theta = 0, its pairs under a known Sim(3),
and that it pulls a displaced pose back."""

import math

import numpy as np
import torch

from photoreg.geometry.rotation import random_rotation
from photoreg.geometry.sim3 import Sim3
from photoreg.geometry.transform import transform_model
from photoreg.registration.hypotheses import model_cloud
from photoreg.registration.refine import GeometryTerm



def _flat_box(seed, n=3000, sides=(2.0, 1.4, 1.0)):
    """Flat Gaussians on the faces of a box, each with its smallest axis along its face's normal (as a
    trained model's splats lie on the surface). Unlike a sphere, a box's faces fix all seven
    parameters of a similarity by point-to-plane distances alone."""
    from photoreg.model import GaussianModel

    g = np.random.default_rng(seed)
    half = np.asarray(sides) / 2
    areas = np.array([sides[1] * sides[2], sides[0] * sides[2], sides[0] * sides[1]])
    axis = g.choice(3, n, p=areas / areas.sum())
    sign = g.choice([-1.0, 1.0], n)
    p = g.uniform(-half, half, (n, 3))
    p[np.arange(n), axis] = sign * half[axis]
    nrm = np.zeros((n, 3))
    nrm[np.arange(n), axis] = sign
    z = np.array([0.0, 0.0, 1.0])
    q = np.concatenate([(1 + nrm @ z)[:, None], np.cross(np.broadcast_to(z, nrm.shape), nrm)], 1)
    q[nrm[:, 2] < -0.5] = [0.0, 1.0, 0.0, 0.0]  # z -> -z: half a turn about x
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    ls = np.log(np.array([0.03, 0.03, 0.003]))[None].repeat(n, 0)
    colours = g.uniform(0.1, 0.9, (n, 3))
    return GaussianModel(torch.tensor(p, dtype=torch.float32), torch.tensor(q, dtype=torch.float32),
                         torch.tensor(ls, dtype=torch.float32), torch.full((n,), 4.0),
                         torch.tensor((colours - 0.5) / 0.28209479177387814, dtype=torch.float32)[:, None, :])


def _pair(seed=0):
    a = _flat_box(seed)
    G = Sim3(torch.tensor(2.5, dtype=torch.float64), random_rotation(torch.Generator().manual_seed(seed)),
             torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64))  # A -> B's own frame
    b = transform_model(a, G)
    return model_cloud(a), model_cloud(b), G.inverse()


def test_jacobian_at_zero_matches_the_closed_form():
    ca, cb, truth = _pair()
    small = Sim3(truth.scale * 1.01, truth.R, truth.t + 0.01)  # off the truth: residuals are not all zero
    g = GeometryTerm(ca, cb, weight=0.7)
    assert g.pair(small) > 1000
    p, ext = np.array([0.1, 0.2, -0.1]), 2.0
    J = g.jacobian(np.zeros(7), p, ext)
    # d/d theta of w * n . (exp(ds) R(dw) (x - p) + p + ext dt - q) / u at theta = 0
    x, n = g.x - p, g.m
    want = 0.7 / ca.unit * np.concatenate([np.einsum("ij,ij->i", n, x)[:, None], np.cross(x, n), ext * n], 1)
    np.testing.assert_allclose(J, want, rtol=1e-6, atol=1e-6 * np.abs(want).max())


def test_residuals_vanish_at_the_truth_and_grow_off_it():
    ca, cb, truth = _pair(1)
    g = GeometryTerm(ca, cb, weight=1.0)
    g.pair(truth)
    p = np.zeros(3)
    at_truth = np.abs(g.residual(np.zeros(7), p, 1.0))
    # exact copies: every pair is a point and its own copy (float32 means: ~1e-6 of a spacing)
    assert at_truth.max() < 1e-4
    off = np.abs(g.residual(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01]), p, 1.0))
    assert off.mean() > 100 * at_truth.mean() + 1e-3


def test_gauss_newton_on_the_term_alone_returns_a_displaced_pose_to_the_truth():
    """The term's own least-squares step (what it adds to refinement's normal equations) undoes a small
    displacement of B: rotation 0.5 deg, scale 1 %, translation 1 % of the extent."""
    from photoreg.geometry.rotation import rotation_angle, rotvec_to_matrix

    ca, cb, truth = _pair(2)
    d = Sim3(torch.tensor(1.01, dtype=torch.float64),
             rotvec_to_matrix(torch.tensor([0.0, math.radians(0.5), 0.0], dtype=torch.float64)),
             torch.tensor([0.02, 0.0, -0.01], dtype=torch.float64))
    start = d @ truth
    g = GeometryTerm(ca, cb, weight=1.0)
    g.pair(start)
    p, ext = np.zeros(3), 2.0
    theta = np.zeros(7)
    for _ in range(5):  # Gauss-Newton on the fixed pairs
        r, J = g.residual(theta, p, ext), g.jacobian(theta, p, ext)
        theta = theta - np.linalg.lstsq(J, r, rcond=None)[0]
    from photoreg.registration.refine import delta_sim3

    est = delta_sim3(torch.as_tensor(theta), torch.as_tensor(p), ext) @ start
    assert math.degrees(float(rotation_angle(est.R @ truth.R.T))) < 0.05
    assert abs(float(est.scale / truth.scale) - 1) < 1e-3


def test_the_pairs_are_standardised_by_their_spread():
    """B = A with each centre moved along its own normal by N(0, sigma): the pair distances' MAD is
    about 0.6745 sigma (in A's spacings), so against pixel residuals N(0, tau) the gain is tau / sigma
    (both MADs carry the same 0.6745) times A's spacing."""
    a = _flat_box(3, n=4000)
    from photoreg.geometry.rotation import quat_to_matrix

    R = quat_to_matrix(a.quats.double() / a.quats.double().norm(dim=1, keepdim=True))
    normals = R[:, :, 2]  # the box's flat axis is each Gaussian's local z
    g = np.random.default_rng(0)
    sigma, tau = 0.004, 0.03
    b = a.replace(means=(a.means.double() + normals * torch.as_tensor(g.normal(0, sigma, (len(a), 1)))).float())
    ca, cb = model_cloud(a, smooth_k=0), model_cloud(b, smooth_k=0)
    term = GeometryTerm(ca, cb)
    ident = Sim3(torch.tensor(1.0, dtype=torch.float64), torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    assert term.pair(ident) > 4000
    term.standardise_against(g.normal(0, tau, 50_000))
    want = tau / sigma * ca.unit
    assert abs(term.gain / want - 1) < 0.1, (term.gain, want)
