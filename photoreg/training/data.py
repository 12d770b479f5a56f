"""Training data for the trainer: posed, undistorted images at the training resolution.

A data set is a list of :class:`photoreg.camera.Camera` (pinhole, undistorted, at the training
resolution) and one float32 (H, W, 3) image in [0, 1] per camera, plus optional SfM points.

Where the images carry lens distortion (instant-ngp / nerfstudio ``transforms.json`` with
``k1 k2 p1 p2 [k3 k4]``, or a COLMAP camera file with a distorted model such as SIMPLE_RADIAL or
OPENCV given as ``distortion=``), each image is undistorted with OpenCV into the pinhole camera of
the camera file (remapped at about the image's own resolution, then area-resized to the training
width), so the images match the pinhole model the renderer draws.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError

__all__ = ["TrainingData", "load_training_data", "find_dataset_files", "Distortion"]

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


@dataclass(frozen=True)
class Distortion:
    """An OpenCV distortion model of the ORIGINAL images: intrinsics (in pixels of an image of
    size width x height) and coefficients (k1, k2, p1, p2[, k3, ...]) in OpenCV's order."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    coeffs: tuple

    def scaled_to(self, width: int, height: int) -> "Distortion":
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                       width=width, height=height)

    @property
    def is_identity(self) -> bool:
        return all(abs(c) < 1e-12 for c in self.coeffs)


@dataclass
class TrainingData:
    cameras: list  # Camera per image, at the training resolution (pinhole, undistorted)
    images: list  # torch float32 (H, W, 3) in [0, 1]
    points: np.ndarray | None = None  # (P, 3) SfM points (world frame of the cameras)
    colors: np.ndarray | None = None  # (P, 3) uint8
    notes: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.cameras)

    def subset(self, index) -> "TrainingData":
        index = list(index)
        return TrainingData([self.cameras[i] for i in index], [self.images[i] for i in index],
                            self.points, self.colors, list(self.notes))


# --------------------------------------------------------------------------------------------
# finding the files
# --------------------------------------------------------------------------------------------
def _has_images(d: Path) -> bool:
    return d.is_dir() and any(p.suffix in IMAGE_EXTS for p in d.iterdir())


def find_dataset_files(folder) -> dict:
    """Locate cameras, images, SfM points and a distortion camera in a data folder.

    cameras: cameras.json, transforms.json, a COLMAP model (the folder itself, sparse/0, sparse) or
    LLFF poses_bounds.npy;
    images: images/, else images_2, images_4, images_8 (the first present);
    points: sparse/0/points3D.bin|txt, sparse/points3D.*, sparse_points/points3D.*, points3D.*, else a
    transforms.json's ply_file_path (nerfstudio);
    distortion: a COLMAP cameras_distorted.bin|txt beside the points (the original photos' model)."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(root, "not a directory (expected a folder with images and cameras)")
    found: dict = {}
    for name in ("cameras.json", "transforms.json"):
        if (root / name).is_file():
            found["cameras"] = root / name
            break
    if "cameras" not in found:
        for sub in (root, root / "sparse" / "0", root / "sparse"):
            if (sub / "images.bin").is_file() or (sub / "images.txt").is_file():
                found["cameras"] = sub
                break
    if "cameras" not in found and (root / "poses_bounds.npy").is_file():  # LLFF
        found["cameras"] = root / "poses_bounds.npy"
    for name in ("images", "images_2", "images_4", "images_8"):
        if _has_images(root / name):
            found["images"] = root / name
            break
    for sub in (root / "sparse" / "0", root / "sparse", root / "sparse_points", root):
        for ext in (".bin", ".txt"):
            if (sub / f"points3D{ext}").is_file() and "points" not in found:
                found["points"] = sub / f"points3D{ext}"
        for ext in (".bin", ".txt"):
            if (sub / f"cameras_distorted{ext}").is_file() and "distortion" not in found:
                found["distortion"] = sub / f"cameras_distorted{ext}"
    if "points" not in found and found.get("cameras") is not None and found["cameras"].name == "transforms.json":
        from ..io.cameras import transforms_points_path

        ply = transforms_points_path(found["cameras"])  # nerfstudio's ply_file_path
        if ply is not None:
            found["points"] = ply
    if "cameras" not in found:
        raise InputError(root, "no cameras found (looked for cameras.json, transforms.json, a COLMAP model, "
                               "LLFF poses_bounds.npy)")
    if "images" not in found:
        if "transforms.json" in str(found["cameras"]):
            found["images"] = root  # transforms.json file paths are relative to its folder
        else:
            raise InputError(root, "no image folder found (looked for images/, images_2/, images_4/, images_8/)")
    return found


def _transforms_distortion(path: Path) -> dict[int, Distortion] | Distortion | None:
    """OpenCV distortion from a transforms.json (top level, or per frame)."""
    with open(path) as fh:
        data = json.load(fh)
    keys = ("k1", "k2", "p1", "p2", "k3", "k4")

    def from_dict(d, base):
        g = lambda k: d.get(k, base.get(k))  # noqa: E731
        coeffs = [float(g(k) or 0.0) for k in keys]
        if all(c == 0.0 for c in coeffs):
            return None
        if coeffs[5] == 0.0:
            coeffs = coeffs[:5] if coeffs[4] != 0.0 else coeffs[:4]
        else:  # OpenCV's rational model order: k1 k2 p1 p2 k3 k4 k5 k6
            coeffs = coeffs + [0.0, 0.0]
        w, h = float(g("w")), float(g("h"))
        return Distortion(float(g("fl_x")), float(g("fl_y") or g("fl_x")), float(g("cx") or w / 2),
                          float(g("cy") or h / 2), int(w), int(h), tuple(coeffs))

    frames = data.get("frames", [])
    per_frame = {i: from_dict(f, data) for i, f in enumerate(frames)
                 if any(k in f for k in keys + ("fl_x",))}
    if per_frame:
        top = from_dict(data, {}) if all(k in data for k in ("fl_x", "w", "h")) else None
        return {i: per_frame.get(i, top) for i in range(len(frames))}
    if not all(k in data for k in ("fl_x", "w", "h")):
        return None
    return from_dict(data, {})


def _colmap_distortion(path: Path) -> Distortion | None:
    from ..io.cameras import read_colmap_cameras_bin, read_colmap_cameras_txt

    cams = read_colmap_cameras_bin(path) if path.suffix == ".bin" else read_colmap_cameras_txt(path)
    if len(cams) != 1:
        raise InputError(path, f"expected one camera in the distortion file, found {len(cams)}")
    c = next(iter(cams.values()))
    d = [float(x) for x in c.distortion]
    model = c.model
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return None
    if model == "SIMPLE_RADIAL":
        coeffs = (d[0], 0.0, 0.0, 0.0)
    elif model == "RADIAL":
        coeffs = (d[0], d[1], 0.0, 0.0)
    elif model == "OPENCV":
        coeffs = tuple(d[:4])
    elif model == "FULL_OPENCV":
        coeffs = (d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7])
    else:
        raise InputError(path, f"camera model {model} cannot be undistorted here (pinhole-like models only)")
    return Distortion(c.fx, c.fy, c.cx, c.cy, int(c.width), int(c.height), coeffs)


def _image_path(images_dir: Path, cam_name: str, cameras_file: Path) -> Path | None:
    cands = []
    if cam_name:
        rel = Path(cam_name)
        for base in (cameras_file.parent if cameras_file.is_file() else cameras_file, images_dir):
            cands.append(base / rel)
        cands.append(images_dir / rel.name)
        stem = rel.name if rel.suffix.lower() not in IMAGE_EXTS else rel.stem
        for ext in IMAGE_EXTS:
            cands.append(images_dir / f"{stem}{ext}")
            cands.append(images_dir / f"{rel.name}{ext}")
    for c in cands:
        if c.is_file():
            return c
    return None


# --------------------------------------------------------------------------------------------
# loading
# --------------------------------------------------------------------------------------------
def _undistort(img: np.ndarray, dist: Distortion, cam: Camera) -> np.ndarray:
    """Undistort `img` (taken with `dist`'s camera, at any resolution) into pinhole `cam` (resized
    to about the image's own width)."""
    import cv2

    h, w = img.shape[:2]
    dist = dist.scaled_to(w, h)
    target = cam.resized(w)  # the pinhole camera at the image's own width
    K = np.array([[dist.fx, 0, dist.cx - 0.5], [0, dist.fy, dist.cy - 0.5], [0, 0, 1]], np.float64)
    # photoreg's pixel centres are at +0.5 (cx in photoreg = OpenCV cx + 0.5)
    Kn = np.array([[target.fx, 0, target.cx - 0.5], [0, target.fy, target.cy - 0.5], [0, 0, 1]], np.float64)
    m1, m2 = cv2.initUndistortRectifyMap(K, np.array(dist.coeffs, np.float64), None, Kn,
                                         (target.width, target.height), cv2.CV_32FC1)
    return cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _resize(img: np.ndarray, width: int, height: int) -> np.ndarray:
    import cv2

    if img.shape[1] == width and img.shape[0] == height:
        return img
    interp = cv2.INTER_AREA if width < img.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(img, (width, height), interpolation=interp)


def load_training_data(images=None, cameras=None, *, data=None, points=None, distortion=None,
                       width: int | None = 200, load_points: bool = True, progress: bool = False
                       ) -> TrainingData:
    """Cameras + undistorted images at the training width (None: the cameras' own width).

    data: a folder (see :func:`find_dataset_files`); images / cameras / points / distortion
    override what is found there. distortion: a COLMAP cameras file with the original photos'
    distorted model (a transforms.json's own k1.. are used automatically)."""
    from PIL import Image

    from ..io import read_cameras, read_colmap_points3d
    from ..progress import progress_bar

    found = find_dataset_files(data) if data is not None else {}
    cameras = Path(cameras) if cameras is not None else found.get("cameras")
    images = Path(images) if images is not None else found.get("images")
    if cameras is None:
        raise InputError(data or ".", "no cameras given")
    if images is None:
        images = cameras.parent if cameras.is_file() else cameras
    points = Path(points) if points is not None else (found.get("points") if load_points else None)
    distortion = Path(distortion) if distortion is not None else found.get("distortion")

    cams = read_cameras(cameras)
    notes = [f"cameras: {cameras}", f"images: {images}"]
    dist_per: dict = {}
    if cameras.is_file() and cameras.suffix == ".json":
        with open(cameras) as fh:
            is_transforms = isinstance(json.load(fh), dict)
        if is_transforms:
            d = _transforms_distortion(cameras)
            if isinstance(d, dict):
                dist_per = d
            elif d is not None:
                dist_per = {i: d for i in range(len(cams))}
    if distortion is not None:
        d = _colmap_distortion(distortion)
        if d is not None:
            dist_per = {i: d for i in range(len(cams))}
        notes.append(f"distortion: {distortion}")
    if dist_per:
        notes.append("images undistorted with OpenCV into the cameras' pinhole model")

    out_cams, out_imgs = [], []
    bar = progress_bar(len(cams), "loading images", progress)
    for i, cam in enumerate(cams):
        path = _image_path(Path(images), cam.name, cameras)
        if path is None:
            raise InputError(images, f"no image for camera {i} ({cam.name!r})")
        with Image.open(path) as im:
            arr = np.asarray(im.convert("RGB"))
        h, w = arr.shape[:2]
        if abs(w / h - cam.width / cam.height) > 0.02:
            raise InputError(path, f"image is {w}x{h} but its camera is {cam.width}x{cam.height} "
                                   f"(different aspect ratio)")
        d = dist_per.get(i)
        if d is not None and not d.is_identity:
            arr = _undistort(arr, d, cam)
        tw = int(width) if width else cam.width
        tcam = cam.resized(tw)
        arr = _resize(arr, tcam.width, tcam.height)
        out_cams.append(tcam)
        out_imgs.append(torch.from_numpy(arr.astype(np.float32) / 255.0))
        bar.update(1)
    bar.close()

    pts = cols = None
    if points is not None:
        if points.suffix.lower() == ".ply":
            from ..io.ply import read_ply_vertices

            v = read_ply_vertices(points)
            pts = np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64)
            cols = (np.stack([v["red"], v["green"], v["blue"]], 1).astype(np.uint8)
                    if "red" in v else np.full((len(pts), 3), 128, np.uint8))
        else:
            pts, cols, _ = read_colmap_points3d(points)
        notes.append(f"points: {points} ({len(pts)})")
    return TrainingData(out_cams, out_imgs, pts, cols, notes)


def view_directions(cameras) -> np.ndarray:
    """Unit viewing directions (camera z axes in world) of cameras, (N, 3)."""
    return np.stack([c.R_c2w[:, 2].numpy() for c in cameras])


def look_at_centre(cameras) -> np.ndarray:
    """The point closest (least squares) to all optical axes."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.R_c2w[:, 2].numpy()
        o = c.center.numpy()
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.solve(A + 1e-9 * np.eye(3), b)


def camera_extent(cameras) -> float:
    """INRIA's scene radius: 1.1 x the largest distance of a camera centre from their mean."""
    cs = np.stack([c.center.numpy() for c in cameras])
    r = float(np.linalg.norm(cs - cs.mean(0), axis=1).max()) * 1.1
    return r if math.isfinite(r) and r > 0 else 1.0
