"""Regression on a real trained model (../shared/data/wild, a Brush-trained object without cameras):
two independent-looking parts of it under a random Sim(3) register; the part against its mirror
image does not. The truth comes from the cut (photoreg/eval/pairs.py)."""

from pathlib import Path

import pytest

import photoreg
from photoreg.eval.pairs import errors, make_pair, mirrored, random_sim3, robust_extent
from photoreg.geometry.transform import transform_model
from photoreg.registration.pipeline import RegistrationConfig, register

WILD = Path(__file__).resolve().parents[2] / "shared" / "data" / "wild" / "leica_sofort_top8192" / "leica-sofort-top8192.ply"
pytestmark = pytest.mark.skipif(not WILD.is_file(), reason=f"real model not found at {WILD} (../shared/data)")
CONFIG = RegistrationConfig(refine_widths=(64, 128), progress=False)


@pytest.fixture(scope="module")
def model():
    return photoreg.load_model(WILD)


def test_two_perturbed_parts_of_a_real_model_register_without_cameras(model):
    p = make_pair(model, 0.5, seed=7)
    r = register(p.a, p.b, config=CONFIG)
    e = errors(r.transform, p.truth, p.b.means, robust_extent(p.a.means))
    assert r.success, r.reason
    # the benchmark's success bound (benchmarks/wild.py); its measured errors are 0.2-0.5 deg here
    assert e["rot_deg"] < 2.0 and e["trans_pct"] < 2.0 and e["scale_pct"] < 2.0, e


def test_a_part_against_its_mirror_image_is_refused(model):
    import numpy as np

    p = make_pair(model, 0.5, seed=8)
    b = transform_model(mirrored(p.a), random_sim3(np.random.default_rng(3), robust_extent(p.a.means)))
    r = register(p.a, b, config=CONFIG)
    assert not r.success and r.confidence < CONFIG.min_confidence
