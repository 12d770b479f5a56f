"""A fleet of submaps (photoreg.multi): candidate pairs by retrieval, in-process and Ray engines,
resuming after a kill, retries, and adding a submap to a map.

Oracles: the procedural street's ground truth (photoreg.demo.fleet), with tolerances of twice the
benchmark targets (0.3 deg rotation, 0.5 % of the street's extent translation, 0.5 % scale; the
submaps here are the same kind as the benchmark's), and the true overlaps of the camera sets.
Everything on tiny submaps (4 + 1 of them, ~3000 Gaussians, 160 px views)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from photoreg.demo.fleet import fleet_errors, make_fleet
from photoreg.multi import fleet as fleet_mod
from photoreg.multi.candidates import Retrieval, candidate_pairs, component_of
from photoreg.multi.fleet import FleetConfig, add_to_map, fast_config, register_fleet
from photoreg.registration.pipeline import prepare_views

ROT_TOL, TRANS_TOL, SCALE_TOL = 2 * 0.3, 2 * 0.005, 2 * 0.005
SEED = 300  # a test seed: neither the benchmark's tuning seeds (100-102) nor its reported ones
FC = FleetConfig(neighbours=2)


def _assert_accurate(transforms, data, models=None):
    errs = fleet_errors(transforms, data, models)
    assert errs
    for e in errs:
        assert e["placed"], e
        assert e["rotation_deg"] < ROT_TOL, e
        assert e["translation_frac"] < TRANS_TOL, e
        assert e["scale_rel"] < SCALE_TOL, e


def _same(ta, tb, atol=1e-9):
    assert len(ta) == len(tb)
    for a, b in zip(ta, tb):
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(a.matrix().numpy(), b.matrix().numpy(), atol=atol, rtol=0)


@pytest.fixture(scope="module")
def data():
    return make_fleet(4, seed=SEED, extra=1)


@pytest.fixture(scope="module")
def reference(data, tmp_path_factory):
    """An uninterrupted in-process run over the first 4 submaps, with an output dir (the map)."""
    out = tmp_path_factory.mktemp("map")
    res = register_fleet(data["models"][:4], data["cameras"][:4], fast_config(), fleet_config=FC, outdir=out)
    return res, out


def test_candidate_pairs_recall_true_overlaps():
    d = make_fleet(10, seed=SEED + 1, n_floaters=0)
    n = len(d["models"])
    cfg = fast_config()
    views = [prepare_views(m, c, cfg)[1] for m, c in zip(d["models"], d["cameras"])]
    ret = Retrieval.build(views)
    pairs, info = candidate_pairs(ret.scores(), 3, secondary=ret.similarity())
    ov = np.asarray(d["overlap"])
    assert len(pairs) <= 4 * n
    assert len(pairs) < n * (n - 1) // 2  # not every pair
    strong = [(i, j) for i in range(n) for j in range(i + 1, n) if ov[i, j] >= 0.5]
    medium = [(i, j) for i in range(n) for j in range(i + 1, n) if ov[i, j] >= 0.3]
    assert strong and all(p in pairs for p in strong), [p for p in strong if p not in pairs]
    assert np.mean([p in pairs for p in medium]) >= 0.8
    assert component_of(n, pairs) == set(range(n))


def test_candidate_growth_connects_an_outlier_within_budget():
    # models 0-3 alike, model 4 most similar to nothing: k = 1 leaves it out, growth brings it in
    S = np.full((5, 5), 0.1)
    for i in range(4):
        for j in range(4):
            S[i, j] = 0.9 - 0.01 * abs(i - j)
    S[4, :4] = S[:4, 4] = [0.05, 0.04, 0.03, 0.2]
    S[4, 4] = S[2, 2] = -np.inf
    np.fill_diagonal(S, -np.inf)
    pairs, info = candidate_pairs(S, 1, max_pairs=20)
    assert component_of(5, pairs) == set(range(5))
    pairs, info = candidate_pairs(S, 1, max_pairs=2)
    assert len(pairs) <= 2


def test_inprocess_fleet_places_every_submap(reference, data):
    res, out = reference
    _assert_accurate(res.transforms, data, range(4))
    f = res.fleet
    assert f["engine"] == "inprocess" and f["pairs_attempted"] <= 4 * 4
    assert f["pairs_succeeded"] >= 3 and all(p["wall_s"] > 0 for p in f["pairs"])
    assert len(list((out / "pairs").glob("*.json"))) == f["pairs_attempted"]
    assert (out / "registration.json").exists()


def test_ray_engine_gives_the_same_transforms(reference, data):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        from photoreg.multi.engine import RayEngine

        eng = RayEngine(workers=2)
        res = register_fleet(data["models"][:4], data["cameras"][:4], fast_config(), fleet_config=FC, engine=eng)
        assert res.fleet["engine"] == "ray" and res.fleet["workers"] == 2
        assert len({p["pid"] for p in res.edges if "pid" in p}) >= 1
        _same(res.transforms, reference[0].transforms)
        _assert_accurate(res.transforms, data, range(4))
        # a worker that dies (os._exit) is re-run by Ray: the pair still succeeds, nothing dropped
        res2 = register_fleet(data["models"][:2], data["cameras"][:2], fast_config(), fleet_config=FC, engine=eng,
                              outdir=reference[1] / "ray_exit", faults={(0, 1): ("exit", 1)})
        assert len(list((reference[1] / "ray_exit" / "faults").glob("0-1.*"))) == 1  # it did die once
        assert res2.fleet["pairs"][0]["status"] == "registered" and res2.fleet["pairs_succeeded"] == 1
        _assert_accurate(res2.transforms, data, range(2))
    finally:
        ray.shutdown()


SCRIPT = textwrap.dedent("""
    import sys
    from photoreg.demo.fleet import make_fleet
    from photoreg.multi.fleet import FleetConfig, fast_config, register_fleet
    d = make_fleet(4, seed={seed}, extra=1)
    register_fleet(d["models"][:4], d["cameras"][:4], fast_config(), fleet_config=FleetConfig(neighbours=2),
                   outdir=sys.argv[1])
""")


def test_killed_run_resumes_to_the_same_result(reference, data, tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(Path(fleet_mod.__file__).resolve().parents[2])}
    p = subprocess.Popen([sys.executable, "-c", SCRIPT.format(seed=SEED), str(out)], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 150
        while time.time() < deadline and p.poll() is None:
            if len(list((out / "pairs").glob("*.json"))) >= 2:
                break
            time.sleep(0.2)
        assert p.poll() is None, "the run finished before it could be killed"
        os.killpg(p.pid, signal.SIGKILL)
    finally:
        p.wait()
    done = len(list((out / "pairs").glob("*.json")))
    assert 2 <= done < reference[0].fleet["pairs_attempted"]
    assert not (out / "registration.json").exists()
    assert not list((out / "pairs").glob(".*.part"))  # atomic: no half-written pair file left behind
    res = register_fleet(data["models"][:4], data["cameras"][:4], fast_config(), fleet_config=FC, outdir=out)
    f = res.fleet
    assert f["pairs_resumed"] == done
    assert f["registrations_run"] == f["pairs_attempted"] - done
    _same(res.transforms, reference[0].transforms)
    _assert_accurate(res.transforms, data, range(4))


def test_failing_pair_is_retried_then_recorded(data, tmp_path):
    models, cams = data["models"][:2], data["cameras"][:2]
    res = register_fleet(models, cams, fast_config(), fleet_config=FC, outdir=tmp_path / "a",
                         faults={(0, 1): ("raise", 1)})
    p = res.fleet["pairs"][0]
    assert p["status"] == "registered" and p["attempts"] == 2 and p["success"]
    _assert_accurate(res.transforms, data, range(2))
    res = register_fleet(models, cams, fast_config(), fleet_config=FleetConfig(retries=1), outdir=tmp_path / "b",
                         faults={(0, 1): ("raise", 5)})
    p = res.fleet["pairs"][0]
    assert p["status"] == "error" and p["attempts"] == 2 and "injected failure" in p["error"]
    assert res.fleet["pairs_failed_with_error"] == 1 and res.transforms[1] is None
    assert "failed" in res.reasons[1]


def test_add_places_new_submap_without_reregistering_old_pairs(reference, data, tmp_path, monkeypatch):
    res0, map_dir = reference
    calls = []
    real = fleet_mod.register

    def counting(a, b, *args, **kw):
        calls.append((len(a), len(b)))
        return real(a, b, *args, **kw)

    monkeypatch.setattr(fleet_mod, "register", counting)
    import photoreg.io.ply as ply

    reads = []
    real_read = ply.read_ply
    monkeypatch.setattr(ply, "read_ply", lambda p: reads.append(p) or real_read(p))
    res, reg = add_to_map(map_dir, data["models"][4], data["cameras"][4], outdir=tmp_path / "grown")
    new = [p for p in res.fleet["pairs"] if 4 in (p["i"], p["j"])]
    assert len(calls) == len(new) == res.fleet["registrations_run"] <= FC.neighbours + FC.shortlist
    assert len(calls) < res0.fleet["pairs_attempted"]
    assert len(reads) == len(calls)  # only the members it was registered against were read
    n_new = len(fleet_mod._for_estimation(data["models"][4], "new", fast_config())[0])
    assert all(b == n_new for _, b in calls)  # each registration was of the new submap
    assert len(reg["models"]) == 5 and reg["models"][4]["placed"]
    _assert_accurate(res.transforms, data, range(5))
    # the old members keep (close to) their transforms: their edges were reused, not re-estimated
    _same(res.transforms[:4], res0.transforms, atol=5e-3)
    assert (tmp_path / "grown" / "registration.json").exists()


def test_missing_ray_is_a_photoreg_error(monkeypatch):
    from photoreg.errors import InputError
    from photoreg.multi.engine import make_engine

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(InputError, match=r"photoreg\[ray\]"):
        make_engine("ray")
    with pytest.raises(InputError, match="unknown engine"):
        make_engine("spark")


FAST_OPTIONS = ["--generators", "keypoints", "--match-width", "160", "--verify-width", "48", "--verify-views", "8",
                "--refine-widths", "64,128,256", "--refine-iters", "8", "--refine-views", "6", "--top-k", "4"]


def test_the_command_line_registers_resumes_and_adds(data, tmp_path, capsys):
    """photoreg register --engine inprocess -> a map (registration.json, fused.ply, pairs/); the same
    command again resumes every pair (no registration rerun) to the same transforms; photoreg add places
    a fifth submap, running at most --neighbours registrations."""
    import json

    from photoreg.cli import main
    from photoreg.io import load_model, save_model, write_cameras_json
    from photoreg.io.registration_file import load_registration_transforms

    files, cams = [], []
    for k, (m, c) in enumerate(zip(data["models"], data["cameras"])):
        files.append(str(tmp_path / f"s{k}.ply"))
        cams.append(str(tmp_path / f"s{k}.json"))
        save_model(m, files[-1])
        write_cameras_json(c, cams[-1])
    out = tmp_path / "map"
    argv = ["register", *files[:4], *[f"--cameras=s{k}.ply={cams[k]}" for k in range(4)], "--engine", "inprocess",
            "--neighbours", "2", "-o", str(out), "--quiet", *FAST_OPTIONS]
    assert main(argv) == 0
    doc = json.loads((out / "registration.json").read_text())
    assert doc["fleet"]["engine"] == "inprocess" and doc["fleet"]["pairs_attempted"] <= 4 * 4
    assert all(p["wall_s"] is not None for p in doc["fleet"]["pairs"])
    _, transforms = load_registration_transforms(out / "registration.json")
    _assert_accurate(transforms, data, list(range(4)))
    assert len(load_model(out / "fused.ply")) > len(data["models"][0])
    capsys.readouterr()

    assert main(argv) == 0  # again: every pair from the first run
    doc2 = json.loads((out / "registration.json").read_text())
    assert doc2["fleet"]["pairs_resumed"] == doc["fleet"]["pairs_attempted"]
    assert doc2["fleet"]["registrations_run"] == 0
    _same(load_registration_transforms(out / "registration.json")[1], transforms)

    before = (out / "registration.json").read_bytes()
    assert main(["add", str(out), files[4], "--fuse", "distill", "--quiet"]) == 2  # the new model has no cameras
    assert "--fuse distill needs every model's cameras" in capsys.readouterr().err
    assert (out / "registration.json").read_bytes() == before

    assert main(["add", str(out), files[4], "--cameras", cams[4], "--quiet"]) == 0
    doc3 = json.loads((out / "registration.json").read_text())
    assert len(doc3["models"]) == 5 and doc3["fleet"]["registrations_run"] <= 2
    _, t5 = load_registration_transforms(out / "registration.json")
    _same(t5[:4], transforms, atol=1e-3)  # the old members move only by the re-solved pose graph
    _assert_accurate(t5, data, [4])


def test_fleet_options_are_checked_before_any_work_even_for_two_models(tmp_path, capsys):
    from photoreg.cli import main

    a, b = tmp_path / "a.ply", tmp_path / "b.ply"  # never read: the options are refused first
    for argv, msg in ((["--ray-address", "10.0.0.5:6379", "--engine", "inprocess"], "--ray-address needs --engine ray"),
                      (["--neighbours", "0"], "--neighbours must be at least 1"),
                      (["--engine", "ray", "--workers", "0"], "--workers must be at least 1")):
        assert main(["register", str(a), str(b), "-o", str(tmp_path / "o"), *argv]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
