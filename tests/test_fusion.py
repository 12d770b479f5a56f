"""Visibility fusion (fusion/fuse.py): which Gaussians of each model survive, against a planar
scene where visibility has a closed form (no occlusion: a wall point is seen by a camera exactly when
it projects inside the image), and Sim(3) equivariance."""

import numpy as np
import pytest
import torch

from photoreg.camera import Camera
from photoreg.geometry.sh import C0
from photoreg.geometry.sim3 import Sim3
from photoreg.model import GaussianModel
from photoreg.fusion.fuse import SELECT_AUTO_GAUSSIANS, fuse, fusion_mode, visibility_keep


def _wall(x_lo, x_hi, grey, seed, n=1500):
    """Flat Gaussians covering the plane z = 0 for x in [x_lo, x_hi], y in [-1, 1]."""
    g = np.random.default_rng(seed)
    p = np.stack([g.uniform(x_lo, x_hi, n), g.uniform(-1, 1, n), np.zeros(n)], 1)
    ls = np.log(np.tile([0.06, 0.06, 0.004], (n, 1)))
    return _model(p, ls, grey)


def _model(p, ls, grey):
    n = len(p)
    q = torch.zeros(n, 4)
    q[:, 0] = 1
    sh = torch.full((n, 1, 3), (grey - 0.5) / C0)
    return GaussianModel(torch.tensor(p, dtype=torch.float32), q, torch.tensor(ls, dtype=torch.float32),
                         torch.full((n,), 4.0), sh)


def _cameras(xs):
    return [Camera.look_at((x, 0.0, 2.0), (x, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=50, width=96, height=96)
            for x in xs]


def _in_view(points, cam):
    uv, z = cam.project(torch.as_tensor(points, dtype=torch.float64))
    u, v = uv[:, 0].numpy(), uv[:, 1].numpy()
    return (z.numpy() > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)


@pytest.fixture(scope="module")
def scene():
    # A reconstructed x in [-2, 0.6] from 8 cameras over x in [-1.8, -0.4]; B x in [-0.6, 2] from 5
    # cameras over x in [0.4, 1.8]: both have the strip [-0.6, 0.6], each saw its own end of it more.
    a = _wall(-2.0, 0.6, 0.8, seed=1)
    b = _wall(-0.6, 2.0, 0.2, seed=2)
    # B's floaters: a blob above A's half, between A's cameras and the wall (A's views see through
    # it), and one outside every camera of A (nothing contradicts it)
    g = np.random.default_rng(3)
    blob = np.array([-1.2, 0.0, 1.0]) + g.normal(0, 0.05, (40, 3))
    far = np.array([1.2, 0.0, 1.2]) + g.normal(0, 0.03, (20, 3))
    fl = _model(np.concatenate([blob, far]), np.log(np.full((60, 3), 0.03)), 0.5)
    b = GaussianModel.concatenate([b, fl])
    cams_a, cams_b = _cameras(np.linspace(-1.8, -0.4, 8)), _cameras(np.linspace(0.4, 1.8, 5))
    keep_a, keep_b = visibility_keep([a, b], [cams_a, cams_b], backend="torch")
    return dict(a=a, b=b, cams_a=cams_a, cams_b=cams_b, keep=(keep_a.numpy(), keep_b.numpy()), n_wall_b=1500)


def test_floaters_in_the_other_models_free_space_are_dropped(scene):
    keep_b, n = scene["keep"][1], scene["n_wall_b"]
    assert not keep_b[n:n + 40].any()  # between A's cameras and A's wall
    assert keep_b[n + 40:].all()  # no camera of A sees that far: nothing contradicts it
    assert scene["keep"][0].mean() > 0.5


def test_each_wall_point_is_kept_by_the_model_that_saw_it_from_more_cameras(scene):
    # closed form: on a plane without occlusion a point is on the visible surface of a model in a
    # camera exactly when it projects into the image (and that model covers the point)
    checked = 0
    for own, other, keep, own_cams, other_cams, other_span in (
            (scene["a"], scene["b"], scene["keep"][0], scene["cams_a"], scene["cams_b"], (-0.6, 2.0)),
            (scene["b"], scene["a"], scene["keep"][1], scene["cams_b"], scene["cams_a"], (-2.0, 0.6))):
        p = own.means.double().numpy()[:1500]
        n_own = sum(_in_view(p, c).astype(int) for c in own_cams)
        covered = (p[:, 0] > other_span[0] + 0.1) & (p[:, 0] < other_span[1] - 0.1)
        n_other = sum(_in_view(p, c).astype(int) for c in other_cams) * covered
        # away from frustum edges (a pixel's width) the counts are unambiguous
        near_edge = np.zeros(len(p), bool)
        for c in own_cams + other_cams:
            for d in (-0.03, 0.03):
                near_edge |= _in_view(p + [d, 0, 0], c) != _in_view(p, c)
                near_edge |= _in_view(p + [0, d, 0], c) != _in_view(p, c)
        clear = ~near_edge & (np.abs(n_own - n_other) >= 1)
        expect = ~(n_other > n_own)
        assert clear.sum() > 300
        np.testing.assert_array_equal(keep[:1500][clear], expect[clear])
        checked += int((clear & ~expect).sum())
    assert checked > 100  # both models lose part of the shared strip


def test_visibility_fusion_is_equivariant_under_sim3(scene):
    g = torch.Generator().manual_seed(0)
    from photoreg.geometry.rotation import random_rotation

    G = Sim3(torch.tensor(3.7, dtype=torch.float64), random_rotation(generator=g).double(),
             torch.tensor([0.5, -2.0, 1.0], dtype=torch.float64))
    b_moved = G.apply_to_model(scene["b"])
    cams_b_moved = [G.apply_to_camera(c) for c in scene["cams_b"]]
    fused = fuse([scene["a"], b_moved], [Sim3.identity(), G.inverse()], mode="visibility",
                 cameras=[scene["cams_a"], cams_b_moved], backend="torch")
    keep_a, keep_b = scene["keep"]
    assert len(fused) == keep_a.sum() + keep_b.sum()
    expect = torch.cat([scene["a"].means[torch.from_numpy(keep_a)], scene["b"].means[torch.from_numpy(keep_b)]])
    torch.testing.assert_close(fused.means, expect, atol=1e-4, rtol=1e-4)


def test_surface_renders_use_the_most_visible_gaussians(scene, monkeypatch):
    # faint specks added to both models, the surface-render budget set to B's original count: every
    # surface render gets at most that many Gaussians, B's are exactly its original ones
    # (most_visible keeps their order), so each of B's original Gaussians gets the decision it got
    # without the specks; the specks themselves are judged like any other Gaussian
    import photoreg.fusion.visibility as vis
    import photoreg.rendering as rendering

    g = np.random.default_rng(5)
    specks = [_model(g.uniform([-2, -1, -0.02], [2, 1, 0.02], (3000, 3)), np.log(np.full((3000, 3), 0.002)), 0.5)
              for _ in range(2)]
    for s in specks:
        s.opacity_logits.fill_(-6.0)
    a = GaussianModel.concatenate([scene["a"], specks[0]])
    b = GaussianModel.concatenate([scene["b"], specks[1]])
    torch.testing.assert_close(b.most_visible(len(scene["b"])).means, scene["b"].means)
    sizes, real = [], rendering.render

    def spy(model, *args, **kw):
        sizes.append(len(model))
        return real(model, *args, **kw)

    monkeypatch.setattr(rendering, "render", spy)
    monkeypatch.setattr(vis, "VISIBILITY_GAUSSIANS", len(scene["b"]))
    keep_a, keep_b = visibility_keep([a, b], [scene["cams_a"], scene["cams_b"]], backend="torch")
    assert len(sizes) == len(scene["cams_a"]) + len(scene["cams_b"]) and max(sizes) == len(scene["b"])
    np.testing.assert_array_equal(keep_b.numpy()[:len(scene["b"])], scene["keep"][1])
    # A's budget also takes its 60 largest specks, which barely move its surface
    assert (keep_a.numpy()[:len(scene["a"])] == scene["keep"][0]).mean() > 0.99
    assert keep_a.numpy()[len(scene["a"]):].mean() > 0.5  # specks on A's own wall stay


def test_auto_mode_and_missing_cameras():
    assert fusion_mode("auto", ([1], [2]), (10, 10)) == "select"  # a pair with cameras (fuse.fusion_mode)
    assert fusion_mode("auto", ([1], [2], [3]), (10, 10, 10)) == "visibility"  # select was measured on pairs only
    assert fusion_mode("auto", ([1], [2]), (SELECT_AUTO_GAUSSIANS // 2, SELECT_AUTO_GAUSSIANS // 2)) == "select"
    assert fusion_mode("auto", ([1], [2]), (SELECT_AUTO_GAUSSIANS, 1)) == "visibility"  # its cost grows with size
    assert fusion_mode("auto", (None, [2]), (10, 10)) == "concat"
    assert fusion_mode("auto", None, (10, 10)) == "concat"
    assert fusion_mode("resolve", ([1], [2]), (10, 10)) == "resolve"
    a = _wall(0, 1, 0.5, seed=0, n=20)
    with pytest.raises(ValueError, match="cameras"):
        fuse([a, a], [Sim3.identity(), Sim3.identity()], mode="visibility", cameras=[_cameras([0.5]), []])


# ------------------------------------------------------------------------------------------------
# select fusion (fusion/select.py) and colour harmonisation (fusion/harmonise.py)
# ------------------------------------------------------------------------------------------------
def _textured_wall(x_lo, x_hi, seed, wrong_from=None, wrong_to=None, n=2500):
    """Gaussians on z = 0 coloured by the truth's texture (a function of x, y), except in
    [wrong_from, wrong_to] of x, where they carry a flat wrong grey (a model's guess of a region its
    cameras never saw). Returns the model and the mask of its wrong Gaussians."""
    g = np.random.default_rng(seed)
    p = np.stack([g.uniform(x_lo, x_hi, n), g.uniform(-1.2, 1.2, n), np.zeros(n)], 1)
    ls = np.log(np.tile([0.05, 0.05, 0.004], (n, 1)))
    grey = 0.5 + 0.35 * np.sin(3.0 * p[:, 0]) * np.cos(2.0 * p[:, 1])
    wrong = np.zeros(n, bool) if wrong_from is None else (p[:, 0] > wrong_from) & (p[:, 0] < wrong_to)
    grey = np.where(wrong, 0.08, grey)
    m = _model(p, ls, 0.5)
    sh = m.sh.clone()
    sh[:, 0, :] = torch.tensor((grey - 0.5) / C0, dtype=torch.float32)[:, None]
    return GaussianModel(m.means, m.quats, m.log_scales, m.opacity_logits, sh), wrong


@pytest.fixture(scope="module")
def painted():
    # each model reconstructed the whole wall, right where its cameras looked and wrong (dark) beyond
    a, wrong_a = _textured_wall(-2.0, 2.0, seed=4, wrong_from=0.7, wrong_to=2.0)
    b, wrong_b = _textured_wall(-2.0, 2.0, seed=5, wrong_from=-2.0, wrong_to=-0.7)
    truth, _ = _textured_wall(-2.0, 2.0, seed=6, n=5000)
    cams_a, cams_b = _cameras(np.linspace(-1.8, -0.4, 6)), _cameras(np.linspace(0.4, 1.8, 6))
    test = _cameras(np.linspace(-1.5, 1.5, 7))
    return dict(a=a, b=b, wrong=(wrong_a, wrong_b), truth=truth, cams=(cams_a, cams_b), test=test)


def _psnr_to_truth(model, sc):
    from photoreg.eval.metrics import psnr
    from photoreg.rendering import render

    with torch.no_grad():
        return [psnr(render(model, c, backend="numba").rgb, render(sc["truth"], c, backend="numba").rgb)
                for c in sc["test"]]


def test_select_drops_each_models_guesses_where_the_other_saw(painted):
    sc = painted
    info = {}
    fused = fuse([sc["a"], sc["b"]], [Sim3.identity(), Sim3.identity()], mode="select", cameras=list(sc["cams"]),
                 info=info)
    keep = [k.numpy() for k in info["keep"]]
    for k, wrong, model, other_wrong_side in zip(keep, sc["wrong"], (sc["a"], sc["b"]), (-1, 1)):
        # oracle: by construction, which Gaussians carry the wrong colour; where the other model is
        # wrong, this one's right Gaussians are the only right ones (duplicates elsewhere may go; some
        # are hidden behind the others on this opaque wall, no view asks for them: 0.87 measured)
        x = model.means[:, 0].numpy() * other_wrong_side
        other_wrong_x = x > 0.75
        assert k[wrong].mean() < 0.1, k[wrong].mean()
        assert k[~wrong & other_wrong_x].mean() > 0.75, k[~wrong & other_wrong_x].mean()
    sel = _psnr_to_truth(fused, sc)
    cat = _psnr_to_truth(fuse([sc["a"], sc["b"]], [Sim3.identity()] * 2, mode="concat"), sc)
    single = [_psnr_to_truth(m, sc) for m in (sc["a"], sc["b"])]
    best = single[int(np.argmax([np.mean(s) for s in single]))]
    assert np.mean(sel) > np.mean(cat) + 3 and np.mean(sel) > np.mean(best) + 3, (sel, cat, best)
    assert min(np.array(sel) - np.array(best)) > -0.5


def test_colour_affine_is_exact_in_the_render_and_is_recovered(painted):
    """Closed form: with a black background a render is sum_i w_i c_i with sum_i w_i = alpha, so the
    model whose colours are g c + b renders g rgb + b alpha; fitted back, (1/g, -b/g)."""
    from photoreg.fusion.harmonise import apply_colour_affine, fit_colour_affine
    from photoreg.rendering import render

    m, cam = painted["truth"], painted["test"][3]
    g, b = [1.3, 0.8, 1.1], [-0.05, 0.04, 0.0]
    moved = apply_colour_affine(m, g, b)
    with torch.no_grad():
        r0, r1 = render(m, cam, backend="numba"), render(moved, cam, backend="numba")
    expect = r0.rgb * torch.tensor(g) + r0.alpha[..., None] * torch.tensor(b)
    torch.testing.assert_close(r1.rgb, expect, atol=1e-5, rtol=1e-5)
    fit = fit_colour_affine(moved, m, painted["test"])
    np.testing.assert_allclose(fit["gain"], 1 / np.array(g), atol=5e-3)
    np.testing.assert_allclose(fit["offset"], -np.array(b) / np.array(g), atol=5e-3)
    assert fit["l1_after"] < 0.1 * fit["l1_before"]


def test_select_adam_is_torch_adam():
    """Second implementation: select.Adam against torch.optim.Adam on the same gradients."""
    from photoreg.fusion.select import Adam

    g = torch.Generator().manual_seed(0)
    w0 = torch.randn(500, generator=g)
    grads = [torch.randn(500, generator=g) * 10 ** torch.randint(-3, 2, (1,), generator=g).item() for _ in range(30)]
    w1, w2 = w0.clone().requires_grad_(True), w0.clone().requires_grad_(True)
    ours, ref = Adam(w1, 0.5), torch.optim.Adam([w2], lr=0.5)
    for gr in grads:
        w1.grad, w2.grad = gr.clone(), gr.clone()
        ours.step()
        ref.step()
    assert not torch.equal(w1, w0)
    torch.testing.assert_close(w1, w2, rtol=1e-6, atol=1e-6)


def test_distill_fits_each_model_at_its_own_cameras_and_keeps_selects_gain(painted):
    """fuse(mode="distill"): select's Gaussians optimised to reproduce each model's own render at its own
    cameras. Oracles: that objective, measured by rendering, is lower than select's starting point, and
    against the wall's true texture at views between the cameras it stays where select is (both well
    above concatenation, as in the select test above). Without every model's cameras it is refused."""
    from photoreg.fusion import distill
    from photoreg.rendering import render

    sc = painted
    models, cams, I = [sc["a"], sc["b"]], list(sc["cams"]), [Sim3.identity()] * 2

    def objective(fused):
        with torch.no_grad():
            return float(np.mean([(render(fused, c, backend="numba").rgb - render(m, c, backend="numba").rgb).abs().mean()
                                  for m, cs in zip(models, cams) for c in cs]))

    sel = fuse(models, I, mode="select", cameras=cams)
    info = {}
    # 150 steps at the fine-tune's full rates: the gentler default rates need the default 500 steps to come
    # back below the start (Adam's first steps move every Gaussian by about its rate), 2 min on this scene
    dist = distill.distill_fuse(models, cams, iterations=150, lr_scale=1.0, info=info)
    assert info["iterations"] == 150 and len(info["kept"]) == 2 and info["select"]["with_cameras"]
    assert objective(dist) < 0.97 * objective(sel), (objective(dist), objective(sel))  # it must fall (0.875 of it here)
    d, s = _psnr_to_truth(dist, sc), _psnr_to_truth(sel, sc)
    cat = _psnr_to_truth(fuse(models, I, mode="concat"), sc)
    assert np.mean(d) > np.mean(s) - 0.5 and np.mean(d) > np.mean(cat) + 3, (d, s, cat)
    with pytest.raises(ValueError, match="distill fusion needs every model's cameras"):
        fuse(models, I, mode="distill", cameras=[cams[0], []])


def test_distill_takes_any_number_of_models():
    """Three models, each wrong somewhere another saw: distill (its defaults) keeps select's Gaussians,
    one per kept Gaussian, and lowers the objective select leaves (each model's render at its cameras)."""
    from photoreg.rendering import render

    walls = [_textured_wall(-2.0, 2.0, seed=s, wrong_from=lo, wrong_to=hi)[0]
             for s, lo, hi in ((4, 0.7, 2.0), (5, -2.0, -0.7), (7, -2.0, -1.2))]
    cams = [_cameras(np.linspace(-1.8, -0.4, 6)), _cameras(np.linspace(0.4, 1.8, 6)), _cameras(np.linspace(-0.8, 0.8, 4))]
    I = [Sim3.identity()] * 3

    def objective(fused):
        with torch.no_grad():
            return float(np.mean([(render(fused, c, backend="numba").rgb - render(m, c, backend="numba").rgb).abs().mean()
                                  for m, cs in zip(walls, cams) for c in cs]))

    info, sel_info = {}, {}
    sel = fuse(walls, I, mode="select", cameras=cams, info=sel_info)
    dist = fuse(walls, I, mode="distill", cameras=cams, info=info)
    assert info["kept"] == [int(k.sum()) for k in sel_info["keep"]] and len(dist) == len(sel)
    assert objective(dist) < objective(sel)
