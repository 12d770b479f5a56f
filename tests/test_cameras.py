import json
import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from photoreg.camera import Camera
from photoreg.errors import InputError
from photoreg.io import read_cameras, read_colmap_cameras_bin, read_colmap_points3d
from photoreg.io import write_cameras_json
from photoreg.io.cameras import (
    read_colmap_cameras_txt,
    read_colmap_images_bin,
    read_colmap_images_txt,
    read_colmap_model,
)


def _shared_data() -> Path:
    env = os.environ.get("PHOTOREG_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA = _shared_data()


def _need(*parts) -> Path:
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data {p} is absent (set PHOTOREG_SHARED_DATA to its folder)")
    return p


# The test camera, worked out on paper:
#   centre C = (5, 0, 0), looking along world -x (towards the origin),
#   camera x (right) = world (0, 0, -1), camera y (down) = world (0, -1, 0), camera z = (-1, 0, 0).
#   Camera-to-world rotation (columns x, y, z) = [[0, 0, -1], [0, -1, 0], [-1, 0, 0]].
#   Point P = (0, 1, 2): P - C = (-5, 1, 2) -> camera (x, y, z) = (-2, -1, 5).
#   fx = fy = 100, image 200 x 100 -> cx = 100, cy = 50:
#   u = 100 + 100 * (-2 / 5) = 60,  v = 50 + 100 * (-1 / 5) = 30,  depth 5.
C = [5.0, 0.0, 0.0]
R_C2W = [[0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]]
P = torch.tensor([[0.0, 1.0, 2.0]], dtype=torch.float64)
UV = [60.0, 30.0]
# The same camera in OpenGL axes (x right, y up, looking along -z): columns x, -y, -z.
GL = [[0.0, 0.0, 1.0, 5.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
# COLMAP world-to-camera: R_w2c = R_c2w^T (= R_c2w, symmetric), t = -R_w2c C = (0, 0, 5).
# R_w2c is a half turn about n = (1, 0, -1)/sqrt(2): q = (w, x, y, z) = (0, 1/sqrt2, 0, -1/sqrt2).
QVEC = [0.0, math.sqrt(0.5), 0.0, -math.sqrt(0.5)]
TVEC = [0.0, 0.0, 5.0]


def _check_projection(cam: Camera, uv=UV, depth=5.0):
    got, z = cam.project(P)
    assert got[0].tolist() == pytest.approx(uv, abs=1e-9)
    assert z.item() == pytest.approx(depth, abs=1e-9)


# ------------------------------------------------------------------------------------------
# INRIA cameras.json
# ------------------------------------------------------------------------------------------
def _inria_entry(**over):
    e = {"id": 0, "img_name": "view", "width": 200, "height": 100, "position": C,
         "rotation": R_C2W, "fy": 100.0, "fx": 100.0}
    e.update(over)
    return e


def test_inria_projection(tmp_path):
    straight = _inria_entry(id=1, img_name="straight", position=[0, 0, -5],
                            rotation=np.eye(3).tolist())
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps([_inria_entry(), straight]))
    cams = read_cameras(path)
    assert [c.name for c in cams] == ["view", "straight"]
    _check_projection(cams[0])
    # identity rotation at (0, 0, -5): (0, 1, 2) -> camera (0, 1, 7): u = 100, v = 50 + 100/7
    _check_projection(cams[1], uv=[100.0, 50.0 + 100.0 / 7.0], depth=7.0)
    assert cams[0].cx == 100.0 and cams[0].cy == 50.0
    assert torch.allclose(cams[0].center, torch.tensor(C, dtype=torch.float64))
    # a directory holding cameras.json is found too
    assert len(read_cameras(tmp_path)) == 2


def test_cameras_json_round_trip(tmp_path):
    cams = [
        Camera.look_at([3.0, -2.0, 1.5], [0.1, 0.2, 0.0], fov_deg=50, width=640, height=480,
                       name="a"),
        Camera.look_at([-1.0, 4.0, 0.5], [0.0, 0.0, 0.3], fov_deg=70, width=320, height=240,
                       name="b b"),
    ]
    cams[1] = Camera(R=cams[1].R, t=cams[1].t, fx=300.5, fy=301.25, cx=150.3, cy=121.7,
                     width=320, height=240, name="b b")
    path = tmp_path / "out" / "cams.json"
    path.parent.mkdir()
    write_cameras_json(cams, path)
    assert [p.name for p in path.parent.iterdir()] == ["cams.json"]
    back = read_cameras(path)
    assert len(back) == 2
    for a, b in zip(cams, back):
        assert b.name == a.name and (b.width, b.height) == (a.width, a.height)
        assert (b.fx, b.fy, b.cx, b.cy) == (a.fx, a.fy, a.cx, a.cy)
        assert torch.allclose(a.R, b.R, atol=1e-14, rtol=0)
        assert torch.allclose(a.t, b.t, atol=1e-12, rtol=0)
    entry = json.loads(path.read_text())[0]
    for key in ("id", "img_name", "width", "height", "position", "rotation", "fx", "fy"):
        assert key in entry
    pts = torch.tensor([[0.3, -0.2, 0.1], [1.0, 1.0, 1.0]], dtype=torch.float64)
    for a, b in zip(cams, back):
        assert torch.allclose(a.project(pts)[0], b.project(pts)[0], atol=1e-9)


@pytest.mark.parametrize("entry,pattern", [
    ({"fx": None}, "'fx' is not a number"),
    ({"fx": 0.0}, "focal length fx must be positive"),
    ({"fy": -3.0}, "focal length fy must be positive"),
    ({"width": 0}, "'width' must be a positive integer"),
    ({"height": 10.5}, "'height' must be a positive integer"),
    ({"position": [0.0, float("nan"), 0.0]}, "'position' is not finite"),
    ({"position": [0.0, 1.0]}, "'position' must be a 3 array"),
    ({"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1.01]]}, "not orthonormal"),
    ({"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "reflection"),
    ({"fx": float("inf")}, "'fx' is not finite"),
])
def test_inria_bad_values(tmp_path, entry, pattern):
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps([_inria_entry(**entry)]))
    with pytest.raises(InputError, match=pattern) as info:
        read_cameras(path)
    assert str(path) in str(info.value) and "camera 0" in info.value.problem


def test_inria_missing_keys_and_bad_files(tmp_path):
    path = tmp_path / "cameras.json"
    e = _inria_entry()
    del e["fx"], e["rotation"]
    path.write_text(json.dumps([e]))
    with pytest.raises(InputError, match="missing keys 'rotation', 'fx'"):
        read_cameras(path)
    path.write_text("[{\"id\": 0,")
    with pytest.raises(InputError, match="invalid JSON"):
        read_cameras(path)
    path.write_text("[]")
    with pytest.raises(InputError, match="empty"):
        read_cameras(path)
    path.write_text('{"cameras": []}')
    with pytest.raises(InputError, match="unknown camera JSON format"):
        read_cameras(path)
    (tmp_path / "cams.yaml").write_text("x: 1")
    with pytest.raises(InputError, match="unknown camera file format"):
        read_cameras(tmp_path / "cams.yaml")
    with pytest.raises(InputError, match="no such file"):
        read_cameras(tmp_path / "nothing.json")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="no cameras found"):
        read_cameras(empty)


# ------------------------------------------------------------------------------------------
# transforms.json
# ------------------------------------------------------------------------------------------
def test_transforms_projection(tmp_path):
    data = {"fl_x": 100.0, "fl_y": 100.0, "cx": 100.0, "cy": 50.0, "w": 200, "h": 100,
            "k1": 0.1, "frames": [{"file_path": "images/a.png", "transform_matrix": GL},
                                  {"file_path": "images/b.png", "transform_matrix": GL[:3],
                                   "fl_x": 200.0, "fl_y": 200.0, "cx": 90.0}]}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(data))
    cams = read_cameras(path)
    assert [c.name for c in cams] == ["images/a.png", "images/b.png"]
    _check_projection(cams[0])
    # per-frame intrinsics: u = 90 + 200 * (-2/5) = 10, v = 50 + 200 * (-1/5) = 10
    _check_projection(cams[1], uv=[10.0, 10.0])
    assert len(read_cameras(tmp_path)) == 2  # found in its directory


def test_transforms_camera_angle_and_image_size(tmp_path):
    from PIL import Image

    # camera_angle_x = 90 degrees on a 200 px wide image: f = 100 / tan(45 deg) = 100
    (tmp_path / "train").mkdir()
    Image.new("RGB", (200, 100)).save(tmp_path / "train" / "r_0.png")
    data = {"camera_angle_x": math.pi / 2,
            "frames": [{"file_path": "./train/r_0", "transform_matrix": GL}]}
    path = tmp_path / "transforms_train.json"
    path.write_text(json.dumps(data))
    (cam,) = read_cameras(path)
    assert (cam.width, cam.height, cam.cx, cam.cy) == (200, 100, 100.0, 50.0)
    assert cam.fx == pytest.approx(100.0) and cam.fy == pytest.approx(100.0)
    _check_projection(cam)
    data["frames"][0]["file_path"] = "./train/missing"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="no image size"):
        read_cameras(path)


@pytest.mark.parametrize("change,pattern", [
    ({"frames": []}, "'frames' must be a non-empty list"),
    ({"fl_x": None, "fl_y": None}, "no focal length"),
    ({"fl_x": -1.0}, "focal length fx must be positive"),
    ({"w": 0}, "'w' must be a positive integer"),
    ({"frames": [{"file_path": "a"}]}, "missing key 'transform_matrix'"),
    ({"frames": [{"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]}]},
     "not orthonormal"),
    ({"frames": [{"transform_matrix": [[1, 0, 0], [0, 1, 0]]}]}, "'transform_matrix' must be"),
    ({"frames": [{"transform_matrix": [[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0],
                                       [0, 0, 0, 1]]}]}, "not finite"),
    ({"camera_model": "OPENCV_FISHEYE"}, "not a pinhole"),
])
def test_transforms_bad_values(tmp_path, change, pattern):
    data = {"fl_x": 100.0, "fl_y": 100.0, "w": 200, "h": 100,
            "frames": [{"file_path": "a.png", "transform_matrix": GL}]}
    data.update(change)
    data = {k: v for k, v in data.items() if v is not None}
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=pattern):
        read_cameras(path)


# ------------------------------------------------------------------------------------------
# COLMAP
# ------------------------------------------------------------------------------------------
def _write_colmap_bin(d: Path):
    d.mkdir(parents=True, exist_ok=True)
    cams = struct.pack("<Q", 2)
    cams += struct.pack("<iiQQ4d", 1, 1, 200, 100, 100.0, 100.0, 100.0, 50.0)  # PINHOLE
    cams += struct.pack("<iiQQ4d", 7, 2, 400, 200, 200.0, 190.0, 110.0, 0.05)  # SIMPLE_RADIAL
    (d / "cameras.bin").write_bytes(cams)
    imgs = struct.pack("<Q", 2)
    # name order differs from file order: "b.jpg" first in the file
    imgs += struct.pack("<i7di", 5, *QVEC, *TVEC, 7) + b"b.jpg\0" + struct.pack("<Q", 2)
    imgs += struct.pack("<ddq", 1.0, 2.0, -1) + struct.pack("<ddq", 3.0, 4.0, 12)
    imgs += struct.pack("<i7di", 9, *QVEC, *TVEC, 1) + b"a.jpg\0" + struct.pack("<Q", 0)
    (d / "images.bin").write_bytes(imgs)


def _write_colmap_txt(d: Path):
    d.mkdir(parents=True, exist_ok=True)
    (d / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "1 PINHOLE 200 100 100 100 100 50\n"
        "7 SIMPLE_RADIAL 400 200 200 190 110 0.05\n")
    q = " ".join(repr(v) for v in QVEC)
    t = " ".join(repr(v) for v in TVEC)
    (d / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        f"5 {q} {t} 7 b.jpg\n"
        "1.0 2.0 -1 3.0 4.0 12\n"
        f"9 {q} {t} 1 a.jpg\n"
        "\n")


def _check_colmap(cams):
    assert [c.name for c in cams] == ["a.jpg", "b.jpg"]  # sorted by name
    _check_projection(cams[0])
    # SIMPLE_RADIAL f=200, cx=190, cy=110 (distortion ignored):
    # u = 190 + 200 * (-2/5) = 110, v = 110 + 200 * (-1/5) = 70
    _check_projection(cams[1], uv=[110.0, 70.0])
    assert (cams[1].width, cams[1].height) == (400, 200)


def test_colmap_binary(tmp_path):
    _write_colmap_bin(tmp_path / "sparse" / "0")
    _check_colmap(read_cameras(tmp_path))  # project folder: sparse/0 found
    _check_colmap(read_cameras(tmp_path / "sparse" / "0"))
    _check_colmap(read_cameras(tmp_path / "sparse" / "0" / "images.bin"))
    intr = read_colmap_cameras_bin(tmp_path / "sparse" / "0" / "cameras.bin")
    assert intr[7].model == "SIMPLE_RADIAL" and intr[7].distortion == (0.05,)
    assert (intr[1].fx, intr[1].fy, intr[1].cx, intr[1].cy) == (100.0, 100.0, 100.0, 50.0)
    images = read_colmap_images_bin(tmp_path / "sparse" / "0" / "images.bin")
    assert [im.image_id for im in images] == [5, 9]


def test_colmap_text(tmp_path):
    _write_colmap_txt(tmp_path)
    _check_colmap(read_cameras(tmp_path))
    _check_colmap(read_colmap_model(tmp_path / "cameras.txt"))
    assert read_colmap_cameras_txt(tmp_path / "cameras.txt")[7].fy == 200.0
    assert [im.name for im in read_colmap_images_txt(tmp_path / "images.txt")] == ["b.jpg",
                                                                                   "a.jpg"]


def test_colmap_errors(tmp_path):
    _write_colmap_bin(tmp_path)
    data = (tmp_path / "images.bin").read_bytes()
    (tmp_path / "images.bin").write_bytes(data[:-30])
    with pytest.raises(InputError, match="truncated COLMAP images.bin"):
        read_cameras(tmp_path)
    (tmp_path / "images.bin").unlink()
    with pytest.raises(InputError, match="images.bin is missing"):
        read_cameras(tmp_path / "cameras.bin")
    _write_colmap_bin(tmp_path / "fish")
    (tmp_path / "fish" / "cameras.bin").write_bytes(
        struct.pack("<Q", 2) + struct.pack("<iiQQ8d", 1, 5, 10, 10, *[1.0] * 8)
        + struct.pack("<iiQQ3d", 7, 0, 10, 10, 1.0, 5.0, 5.0)[:-4])
    with pytest.raises(InputError, match="truncated COLMAP cameras.bin"):
        read_cameras(tmp_path / "fish")
    (tmp_path / "fish" / "cameras.bin").write_bytes(
        struct.pack("<Q", 2) + struct.pack("<iiQQ8d", 1, 5, 10, 10, *[1.0] * 8)
        + struct.pack("<iiQQ3d", 7, 0, 10, 10, 1.0, 5.0, 5.0))
    with pytest.raises(InputError, match=r"OPENCV_FISHEYE \(id 5, a fisheye model\) is not supported"):
        read_cameras(tmp_path / "fish")
    (tmp_path / "fish" / "cameras.bin").write_bytes(struct.pack("<Q", 1) + struct.pack(
        "<iiQQ3d", 7, 42, 10, 10, 1.0, 5.0, 5.0))
    with pytest.raises(InputError, match="unknown COLMAP camera model id 42"):
        read_cameras(tmp_path / "fish")
    (tmp_path / "fish" / "cameras.bin").write_bytes(struct.pack("<Q", 2) + struct.pack(
        "<iiQQ4d", 1, 1, 10, 10, 0.0, 1.0, 5.0, 5.0) + struct.pack(
        "<iiQQ3d", 7, 0, 10, 10, 1.0, 5.0, 5.0))
    with pytest.raises(InputError, match="focal length fx must be positive"):
        read_cameras(tmp_path / "fish")
    _write_colmap_txt(tmp_path / "txt")
    (tmp_path / "txt" / "cameras.txt").write_text("1 PINHOLE 200 100 100 100 100\n")
    with pytest.raises(InputError, match="PINHOLE needs 4 parameters, found 3"):
        read_cameras(tmp_path / "txt")


# ------------------------------------------------------------------------------------------
# the real captures in ../shared/data
# ------------------------------------------------------------------------------------------
def test_real_snowmiku_cameras_and_points():
    cams = read_cameras(_need("snowmiku_plush", "cameras.json"))
    assert len(cams) == 97
    for c in cams:
        assert (c.width, c.height, c.cx, c.cy) == (3958, 2968, 1979.0, 1484.0)
        assert c.fx == pytest.approx(3276.9157, abs=1e-3)
    # intrinsics in the COLMAP files agree (SOURCE.txt)
    sparse = _need("snowmiku_plush", "sparse_points")
    und = read_colmap_cameras_bin(sparse / "cameras_undistorted.bin")
    (c_und,) = und.values()
    assert c_und.model == "PINHOLE" and (c_und.width, c_und.height) == (3958, 2968)
    assert (c_und.fx, c_und.cx, c_und.cy) == (cams[0].fx, 1979.0, 1484.0)
    (c_dist,) = read_colmap_cameras_bin(sparse / "cameras_distorted.bin").values()
    assert c_dist.model == "SIMPLE_RADIAL" and (c_dist.width, c_dist.height) == (4032, 3024)
    assert (c_dist.cx, c_dist.cy) == (2016.0, 1512.0)
    assert c_dist.distortion[0] == pytest.approx(0.0321, abs=1e-4)
    # SfM points: the .bin and the .ply agree, and lie in front of the cameras
    xyz, rgb, err = read_colmap_points3d(sparse / "points3D.bin")
    assert xyz.shape == (25784, 3) and rgb.shape == (25784, 3) and (err >= 0).all()
    from photoreg.io import read_ply_vertices

    v = read_ply_vertices(sparse / "points3D.ply")
    ply_xyz = np.stack([v["x"], v["y"], v["z"]], 1)
    assert np.abs(ply_xyz - xyz).max() < 1e-5
    pts = torch.from_numpy(xyz)
    front, inside = [], []
    for c in cams:
        uv, z = c.project(pts)
        ok = z > 0
        front.append(ok.double().mean().item())
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        inside.append(ok.double().mean().item())
    assert min(front) > 0.8  # every camera sees most of the cloud in front of it
    assert np.median(inside) > 0.6  # and most of it inside its image


def test_real_fox_transforms():
    cams = read_cameras(_need("fox", "transforms.json"))
    assert len(cams) == 67
    c0 = cams[0]
    assert c0.name == "images/0001.jpg"
    assert (c0.width, c0.height) == (1080, 1920)
    assert (c0.fx, c0.fy, c0.cx, c0.cy) == (1375.52, 1374.49, 554.558, 965.268)
    # the cameras circle the figurine: the point nearest to all optical axes is in front of
    # every camera and inside every image (the OpenGL -> OpenCV flip gets this right)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c in cams:
        d = c.R_c2w[:, 2].numpy()
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ c.center.numpy()
    target = torch.from_numpy(np.linalg.solve(A, b))[None]
    for c in cams:
        uv, z = c.project(target)
        assert z.item() > 1.0
        assert 0 < uv[0, 0] < c.width and 0 < uv[0, 1] < c.height


# ------------------------------------------------------------------------------------------
# nerfstudio output directory (dataparser_transforms.json + config.yml)
# ------------------------------------------------------------------------------------------
def test_nerfstudio_output_puts_cameras_in_the_exported_frame(tmp_path, monkeypatch):
    from photoreg.geometry.rotation import rotvec_to_matrix

    data_dir = tmp_path / "data" / "scene"
    data_dir.mkdir(parents=True)
    frames = [{"file_path": "images/a.png", "transform_matrix": GL},
              {"file_path": "images/b.png", "transform_matrix": [[0, 0, 1, 3], [0, 1, 0, 0], [-1, 0, 0, 1],
                                                                  [0, 0, 0, 1]]}]
    (data_dir / "transforms.json").write_text(json.dumps(
        {"fl_x": 100.0, "fl_y": 100.0, "cx": 100.0, "cy": 50.0, "w": 200, "h": 100, "frames": frames}))
    R = rotvec_to_matrix(torch.tensor([0.3, -0.5, 0.2], dtype=torch.float64)).numpy()
    b, s = np.array([0.5, -1.0, 2.0]), 0.37
    out = tmp_path / "outputs" / "scene" / "splatfacto" / "2026-01-01_000000"
    out.mkdir(parents=True)
    (out / "dataparser_transforms.json").write_text(json.dumps(
        {"transform": np.hstack([R, b[:, None]]).tolist(), "scale": s}))
    # the shape of nerfstudio's config.yml around the data path (relative to where ns-train ran)
    (out / "config.yml").write_text(
        "!!python/object:nerfstudio.engine.trainer.TrainerConfig\n"
        "pipeline: !!python/object:nerfstudio.pipelines.base_pipeline.VanillaPipelineConfig\n"
        "  datamanager: !!python/object:nerfstudio.data.datamanagers.full_images_datamanager.Config\n"
        "    data: &id001 !!python/object/apply:pathlib.PosixPath\n"
        "    - data\n"
        "    - scene\n"
        "    dataparser: !!python/object:nerfstudio.data.dataparsers.nerfstudio_dataparser.Config\n"
        "      data: *id001\n")
    monkeypatch.chdir(tmp_path / "outputs" / "scene")  # not where ns-train ran: found via the run's ancestors
    original = read_cameras(data_dir / "transforms.json")
    for spec in (out, out / "dataparser_transforms.json"):
        cams = read_cameras(spec)
        assert [c.name for c in cams] == [c.name for c in original]
        g = np.random.default_rng(0)
        for c0, c1 in zip(original, cams):
            # a point in front of the camera, and where it is in nerfstudio's frame: x' = s (R x + b)
            centre = -c0.R.numpy().T @ c0.t.numpy()
            x = centre + c0.R.numpy().T @ np.array([g.uniform(-0.5, 0.5), g.uniform(-0.3, 0.3), 4.0])
            xs = s * (R @ x + b)
            p0 = c0.R.numpy() @ x + c0.t.numpy()
            p1 = c1.R.numpy() @ xs + c1.t.numpy()
            np.testing.assert_allclose(p1, s * p0, atol=1e-9)  # same image point, depth scaled by s
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "dataparser_transforms.json").write_text(json.dumps({"transform": [[1, 0, 0, 0]], "scale": 1.0}))
    with pytest.raises(InputError, match="dataparser_transforms.json"):
        read_cameras(bad)


# ------------------------------------------------------------------------------------------
# LLFF poses_bounds.npy, COLMAP models 12-17, nerfstudio applied_transform / ply_file_path
# ------------------------------------------------------------------------------------------
def _llff_row(R_c2w, centre, H, W, focal, near=1.0, far=10.0):
    """One LLFF row as LLFF's imgs2poses writes it: columns [down, right, backwards] = [y, x, -z] of the
    OpenCV camera axes, then the centre and (H, W, focal)."""
    R = np.asarray(R_c2w, float)
    M = np.stack([R[:, 1], R[:, 0], -R[:, 2], np.asarray(centre, float), [H, W, focal]], axis=1)
    return np.concatenate([M.reshape(-1), [near, far]])


def test_llff_projection_and_image_names(tmp_path):
    from PIL import Image

    rows = np.stack([_llff_row(R_C2W, C, 100, 200, 100.0), _llff_row(np.eye(3), [0, 0, -5], 100, 200, 100.0)])
    np.save(tmp_path / "poses_bounds.npy", rows)
    cams = read_cameras(tmp_path / "poses_bounds.npy")  # no images/: generated names
    assert [c.name for c in cams] == ["image_000", "image_001"]
    _check_projection(cams[0])  # the paper camera: (60, 30) at depth 5
    (tmp_path / "images").mkdir()
    for name in ("b.png", "a.png"):  # row i <-> i-th name in sorted order
        Image.new("RGB", (50, 25)).save(tmp_path / "images" / name)
    cams = read_cameras(tmp_path)  # the folder: poses_bounds.npy found
    assert [c.name for c in cams] == ["a.png", "b.png"]
    assert (cams[0].width, cams[0].height, cams[0].cx, cams[0].cy) == (200, 100, 100.0, 50.0)
    Image.new("RGB", (50, 25)).save(tmp_path / "images" / "c.png")
    with pytest.raises(InputError, match="2 poses but 3 images"):
        read_cameras(tmp_path / "poses_bounds.npy")
    np.save(tmp_path / "bad.npy", rows[:, :15])
    with pytest.raises(InputError, match=r"\(N, 17\)"):
        read_cameras(tmp_path / "bad.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match="junk.npy"):
        read_cameras(tmp_path / "junk.npy")


def test_real_llff_poses_agree_with_the_colmap_model_made_from_them():
    """mold_gold_cape ships poses_bounds.npy; its sparse/0 was triangulated with those poses held fixed
    (SOURCE.txt): the same world-to-camera poses, and the focal length scaled by 912 / 3648."""
    root = _need("mold_gold_cape")
    llff = read_cameras(root / "poses_bounds.npy")
    colmap = {c.name: c for c in read_colmap_model(root / "sparse" / "0")}
    assert len(llff) == 119 and set(c.name for c in llff) == set(colmap)
    for c in llff:
        o = colmap[c.name]
        assert float((c.R - o.R).abs().max()) < 1e-9 and float((c.t - o.t).abs().max()) < 1e-9
        small = c.resized(o.width)
        assert (small.width, small.height) == (o.width, o.height)
        assert small.fx == pytest.approx(o.fx, rel=1e-9) and small.cx == pytest.approx(o.cx, abs=1e-9)


@pytest.mark.parametrize("model,mid,params,why", [
    ("SIMPLE_DIVISION", 12, [100, 50, 50, 0.1], "division-distortion"),
    ("DIVISION", 13, [100, 100, 50, 50, 0.1], "division-distortion"),
    ("SIMPLE_FISHEYE", 14, [100, 50, 50], "fisheye"),
    ("FISHEYE", 15, [100, 100, 50, 50], "fisheye"),
    ("EUCM", 16, [100, 100, 50, 50, 0.5, 1.0], "omnidirectional"),
    ("EQUIRECTANGULAR", 17, [100, 50], "360-degree"),
])
def test_colmap_models_12_to_17_are_parsed_and_refused_by_name(tmp_path, model, mid, params, why):
    # binary cameras.bin: id, model id, width, height, then the model's number of doubles (COLMAP's layout)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "cameras.bin").write_bytes(struct.pack("<QiiQQ", 1, 1, mid, 100, 100)
                                                   + struct.pack(f"<{len(params)}d", *params))
    assert read_colmap_cameras_bin(tmp_path / "bin" / "cameras.bin")[1].model == model
    (tmp_path / "cameras.txt").write_text(f"1 {model} 100 100 " + " ".join(map(str, params)) + "\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 5 1 a.png\n\n")
    assert read_colmap_cameras_txt(tmp_path / "cameras.txt")[1].model == model
    with pytest.raises(InputError, match=f"COLMAP camera model {model} \\(id {mid}, .*{why}"):
        read_colmap_model(tmp_path)


def test_transforms_applied_transform_back_to_the_colmap_frame(tmp_path):
    """nerfstudio's colmap_to_json (process_data/colmap_utils.py): c2w = inverse(w2c); c2w[0:3, 1:3] *= -1;
    c2w = c2w[[0, 2, 1, 3], :]; c2w[2, :] *= -1; applied_transform = eye(4)[:3][[0, 2, 1], :] with row 2
    negated. frame="colmap" must give back the COLMAP cameras."""
    from photoreg.io.cameras import read_transforms_json, transforms_points_path

    rng = np.random.default_rng(0)
    colmap_cams = [Camera.look_at(tuple(rng.uniform(-4, 4, 3)), (0.0, 0.0, 0.0), fov_deg=60, width=64, height=48,
                                  name=f"f{i}.png") for i in range(3)]
    frames = []
    for c in colmap_cams:
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = c.R.double().numpy(), c.t.double().numpy()
        c2w = np.linalg.inv(w2c)
        c2w[0:3, 1:3] *= -1
        c2w = c2w[np.array([0, 2, 1, 3]), :]
        c2w[2, :] *= -1
        frames.append({"file_path": c.name, "transform_matrix": c2w.tolist()})
    applied = np.eye(4)[:3, :][np.array([0, 2, 1]), :]
    applied[2, :] *= -1
    doc = {"fl_x": colmap_cams[0].fx, "fl_y": colmap_cams[0].fy, "w": 64, "h": 48, "frames": frames,
           "applied_transform": applied.tolist(), "ply_file_path": "sparse_pc.ply"}
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    back = read_transforms_json(tmp_path / "transforms.json", frame="colmap")
    for a, b in zip(back, colmap_cams):
        assert float((a.R.double() - b.R.double()).abs().max()) < 1e-9
        assert float((a.center.double() - b.center.double()).abs().max()) < 1e-9
    as_file = read_transforms_json(tmp_path / "transforms.json")
    assert float((as_file[0].center.double() - torch.tensor(applied[:, :3] @ colmap_cams[0].center.double().numpy())
                  ).abs().max()) < 1e-9
    assert transforms_points_path(tmp_path / "transforms.json") is None  # named but absent
    (tmp_path / "sparse_pc.ply").write_text("ply\n")
    assert transforms_points_path(tmp_path / "transforms.json") == tmp_path / "sparse_pc.ply"
    doc.pop("applied_transform")
    (tmp_path / "plain.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="applied_transform"):
        read_transforms_json(tmp_path / "plain.json", frame="colmap")
