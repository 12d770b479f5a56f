"""Read camera poses and intrinsics from the formats 3DGS trainers use; write INRIA cameras.json.

Formats read by :func:`read_cameras` (auto-detected):

* INRIA ``cameras.json``: a list of ``{id, img_name, width, height, position, rotation, fx, fy}``
  where ``position`` is the camera centre and ``rotation`` the camera-to-world rotation in
  OpenCV axes (x right, y down, z forward).  The principal point is the image centre unless the
  entry carries ``cx``/``cy`` (photoreg writes them).
* NeRF / instant-ngp / nerfstudio ``transforms.json``: ``frames[].transform_matrix`` is
  camera-to-world in OpenGL axes (x right, y up, looking along -z); intrinsics ``fl_x fl_y cx cy
  w h`` or ``camera_angle_x`` (``camera_angle_y``) at the top level or per frame.  Distortion
  coefficients are ignored.
* A COLMAP sparse model: a directory (or a file in it) holding ``cameras.bin`` + ``images.bin``
  or ``cameras.txt`` + ``images.txt`` (also found under ``sparse/0`` or ``sparse``).  Pinhole-like
  models (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV) keep f, cx, cy and
  drop the distortion.  COLMAP's pixel convention (pixel centres at +0.5) is photoreg's own.
  The newer models 12-17 (SIMPLE_DIVISION, DIVISION, SIMPLE_FISHEYE, FISHEYE, EUCM,
  EQUIRECTANGULAR) are parsed and refused by name (undistort first; 360-degree cameras have no
  pinhole equivalent), as are the older fisheye models.
* LLFF ``poses_bounds.npy`` (NeRF's LLFF scenes): an (N, 17) float array, row i for the i-th image
  in sorted file-name order: a row-major 3x5 matrix (camera-to-world rotation with columns
  [down, right, backwards], camera centre, then (H, W, focal)) followed by near, far.  To OpenCV
  axes: R_c2w = [col1, col0, -col2].  The principal point is the image centre (LLFF keeps none).
  Image names come from the images/ (else images_N/) folder beside it; without one they are
  ``image_000`` ...
* nerfstudio ``transforms.json`` extras: ``applied_transform`` (the 3x4 transform nerfstudio applied
  to the COLMAP world; ``read_transforms_json(path, frame="colmap")`` undoes it, for models trained
  on the COLMAP model itself) and ``ply_file_path`` (its SfM points, used by ``photoreg train``).

Camera names: INRIA ``img_name``, transforms.json ``file_path``, COLMAP image ``name``.
COLMAP images are returned sorted by name (as the INRIA trainer orders them); the other formats
keep file order.  Every problem is reported as :class:`photoreg.errors.InputError`.
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..camera import Camera
from ..errors import InputError
from .safe import atomic_write

__all__ = [
    "read_cameras", "write_cameras_json", "read_inria_cameras", "read_transforms_json", "read_nerfstudio_output",
    "read_colmap_model", "read_colmap_cameras_bin", "read_colmap_cameras_txt",
    "read_colmap_images_bin", "read_colmap_images_txt", "read_colmap_points3d", "read_llff_poses",
    "transforms_points_path", "ColmapCamera", "ColmapImage",
]

_ORTHO_TOL = 1e-3


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------
def _number(path, where: str, value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(path, f"{where}: '{key}' is not a number ({value!r})")
    try:
        x = float(value)
    except OverflowError:  # a JSON integer beyond the double range
        x = math.inf
    if not math.isfinite(x):
        raise InputError(path, f"{where}: '{key}' is not finite ({value!r})")
    return x


def _size(path, where: str, value, key: str) -> int:
    x = _number(path, where, value, key)
    if x != int(x) or x <= 0:
        raise InputError(path, f"{where}: '{key}' must be a positive integer (got {value!r})")
    return int(x)


def _matrix(path, where: str, value, key: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=object)
    except ValueError:
        arr = None
    if arr is None or arr.shape != shape:
        got = "" if arr is None else f" (got shape {arr.shape})"
        raise InputError(path, f"{where}: '{key}' must be a {'x'.join(map(str, shape))} array"
                               f" of numbers{got}")
    out = np.empty(shape, dtype=np.float64)
    for idx in np.ndindex(shape):
        out[idx] = _number(path, where, arr[idx], key)
    return out


def _check_rotation(path, where: str, R: np.ndarray, what: str = "rotation") -> None:
    with np.errstate(all="ignore"):
        err = np.abs(R.T @ R - np.eye(3)).max()
    if not err <= _ORTHO_TOL:
        raise InputError(path, f"{where}: {what} is not orthonormal (|R^T R - I| = {err:.2g} "
                               f"> {_ORTHO_TOL:g})")
    if np.linalg.det(R) < 0:
        raise InputError(path, f"{where}: {what} is a reflection (determinant -1), not a "
                               f"rotation")


MAX_IMAGE_SIZE = 65536  # pixels per side
MAX_FOV_DEG = 170.0  # a pinhole image wider than this is not a pinhole camera (fisheye: undistort it)
MAX_PIXEL_ASPECT = 10.0  # fx/fy (or fy/fx)


def _check_intrinsics(path, where, fx, fy, cx, cy, width, height) -> None:
    """Intrinsics no real pinhole camera has (they would make rendering meaningless)."""
    if width > MAX_IMAGE_SIZE or height > MAX_IMAGE_SIZE:
        raise InputError(path, f"{where}: image size {width}x{height} is larger than "
                               f"{MAX_IMAGE_SIZE} pixels per side")
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise InputError(path, f"{where}: principal point ({cx:g}, {cy:g}) is outside the "
                               f"{width}x{height} image")
    for key, f, size in (("fx", fx, width), ("fy", fy, height)):
        fov = math.degrees(2 * math.atan(0.5 * size / f))
        if fov > MAX_FOV_DEG:
            raise InputError(path, f"{where}: focal length {key} = {f:g} gives a field of view of "
                                   f"{fov:.1f} deg (more than {MAX_FOV_DEG:g}: not a pinhole camera)")
    if max(fx / fy, fy / fx) > MAX_PIXEL_ASPECT:
        raise InputError(path, f"{where}: fx = {fx:g} and fy = {fy:g} differ more than "
                               f"{MAX_PIXEL_ASPECT:g}x (impossible pixel aspect ratio)")


def _make_camera(path, where, *, R_c2w, center, fx, fy, cx, cy, width, height, name) -> Camera:
    for key, f in (("fx", fx), ("fy", fy)):
        if not f > 0:
            raise InputError(path, f"{where}: focal length {key} must be positive (got {f!r})")
    for key, v in (("cx", cx), ("cy", cy)):
        if not math.isfinite(v):
            raise InputError(path, f"{where}: {key} is not finite")
    if width <= 0 or height <= 0:
        raise InputError(path, f"{where}: image size {width}x{height} is not positive")
    _check_intrinsics(path, where, fx, fy, cx, cy, width, height)
    _check_rotation(path, where, R_c2w)
    if not np.isfinite(center).all():
        raise InputError(path, f"{where}: camera centre is not finite")
    return Camera.from_c2w(torch.from_numpy(R_c2w), torch.from_numpy(center), fx=float(fx),
                           fy=float(fy), cx=float(cx), cy=float(cy), width=int(width),
                           height=int(height), name=str(name))


def _load_json(path):
    try:
        with open(path, "rb") as fh:
            return json.loads(fh.read().decode("utf-8-sig"))
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a JSON file (not UTF-8 text)") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON: {e.msg} at line {e.lineno}, column {e.colno}") \
            from None
    except RecursionError:
        raise InputError(path, "invalid JSON: nested too deeply") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None


# --------------------------------------------------------------------------------------------
# INRIA cameras.json
# --------------------------------------------------------------------------------------------
def _inria_cameras(path, data) -> list[Camera]:
    if not isinstance(data, list):
        raise InputError(path, "an INRIA cameras.json must hold a JSON list of cameras")
    if not data:
        raise InputError(path, "the camera list is empty")
    cams = []
    for i, entry in enumerate(data):
        where = f"camera {i}"
        if not isinstance(entry, dict):
            raise InputError(path, f"{where} is not a JSON object")
        missing = [k for k in ("width", "height", "position", "rotation", "fx", "fy")
                   if k not in entry]
        if missing:
            raise InputError(path, f"{where}: missing key{'s' if len(missing) > 1 else ''} "
                                   f"{', '.join(repr(k) for k in missing)}")
        if "img_name" in entry:
            name = entry["img_name"]
            where = f"camera {i} ({name!r})"
        else:
            name = str(entry.get("id", i))
        width = _size(path, where, entry["width"], "width")
        height = _size(path, where, entry["height"], "height")
        fx = _number(path, where, entry["fx"], "fx")
        fy = _number(path, where, entry["fy"], "fy")
        cx = _number(path, where, entry["cx"], "cx") if "cx" in entry else width / 2
        cy = _number(path, where, entry["cy"], "cy") if "cy" in entry else height / 2
        center = _matrix(path, where, entry["position"], "position", (3,))
        R = _matrix(path, where, entry["rotation"], "rotation", (3, 3))
        cams.append(_make_camera(path, where, R_c2w=R, center=center, fx=fx, fy=fy, cx=cx, cy=cy,
                                 width=width, height=height, name=name))
    return cams


def read_inria_cameras(path) -> list[Camera]:
    """Cameras from an INRIA 3DGS cameras.json."""
    return _inria_cameras(path, _load_json(path))


def write_cameras_json(cameras, path) -> None:
    """Write cameras as an INRIA cameras.json (plus cx, cy), atomically."""
    entries = []
    for i, cam in enumerate(cameras):
        if not isinstance(cam, Camera):
            raise InputError(path, f"camera {i} is a {type(cam).__name__}, not a Camera")
        center = cam.center.tolist()
        rot = cam.R_c2w.tolist()
        nums = [*center, *sum(rot, []), cam.fx, cam.fy, cam.cx, cam.cy]
        if not all(math.isfinite(x) for x in nums):
            raise InputError(path, f"camera {i} ({cam.name!r}) has non-finite values")
        entries.append({
            "id": i, "img_name": cam.name, "width": int(cam.width), "height": int(cam.height),
            "position": center, "rotation": rot,
            "fy": float(cam.fy), "fx": float(cam.fx), "cx": float(cam.cx), "cy": float(cam.cy),
        })
    text = "[" + ",\n ".join(json.dumps(e) for e in entries) + "]\n"
    with atomic_write(path, "w") as fh:
        fh.write(text)


# --------------------------------------------------------------------------------------------
# transforms.json (NeRF / instant-ngp / nerfstudio)
# --------------------------------------------------------------------------------------------
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])
_NON_PINHOLE = {"OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE", "FISHEYE624"}


def _image_size(path, frame_path: str | None) -> tuple[int, int] | None:
    if not frame_path or not isinstance(frame_path, str):
        return None
    base = Path(path).parent / frame_path
    candidates = [base] if base.suffix else []
    candidates += [base.with_name(base.name + ext) for ext in (".png", ".jpg", ".jpeg")]
    for cand in candidates:
        if cand.is_file():
            try:
                from PIL import Image

                with Image.open(cand) as im:
                    return im.size
            except Exception:  # unreadable image: report as missing size below
                return None
    return None


def _transforms_cameras(path, data) -> list[Camera]:
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError(path, "transforms.json: 'frames' must be a non-empty list")
    model = data.get("camera_model")
    cams = []
    for i, frame in enumerate(frames):
        where = f"frame {i}"
        if not isinstance(frame, dict):
            raise InputError(path, f"{where} is not a JSON object")
        name = frame.get("file_path", f"frame_{i}")
        if not isinstance(name, str):
            name = str(name)
        where = f"frame {i} ({name!r})"
        if "transform_matrix" not in frame:
            raise InputError(path, f"{where}: missing key 'transform_matrix'")

        def get(key):
            return frame[key] if key in frame else data.get(key)

        fmodel = get("camera_model") or model
        if isinstance(fmodel, str) and fmodel.upper() in _NON_PINHOLE:
            raise InputError(path, f"{where}: camera model {fmodel} is not a pinhole camera")
        m = frame["transform_matrix"]
        try:
            rows = len(m)
        except TypeError:
            rows = 0
        M = _matrix(path, where, m, "transform_matrix", (rows if rows in (3, 4) else 4, 4))
        if rows == 4 and np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise InputError(path, f"{where}: transform_matrix's last row is not [0, 0, 0, 1]")
        _check_rotation(path, where, M[:3, :3], "transform_matrix's rotation")

        w, h = get("w"), get("h")
        if w is None or h is None:
            size = _image_size(path, frame.get("file_path"))
            if size is None:
                raise InputError(path, f"{where}: no image size ('w', 'h') and the image "
                                       f"cannot be read to find it")
            w, h = size if w is None and h is None else (w or size[0], h or size[1])
        width = _size(path, where, w, "w")
        height = _size(path, where, h, "h")

        fx = fy = None
        if get("fl_x") is not None:
            fx = _number(path, where, get("fl_x"), "fl_x")
        elif get("camera_angle_x") is not None:
            ax = _number(path, where, get("camera_angle_x"), "camera_angle_x")
            if not 0 < ax < math.pi:
                raise InputError(path, f"{where}: camera_angle_x {ax} is not in (0, pi)")
            fx = 0.5 * width / math.tan(0.5 * ax)
        if get("fl_y") is not None:
            fy = _number(path, where, get("fl_y"), "fl_y")
        elif get("camera_angle_y") is not None:
            ay = _number(path, where, get("camera_angle_y"), "camera_angle_y")
            if not 0 < ay < math.pi:
                raise InputError(path, f"{where}: camera_angle_y {ay} is not in (0, pi)")
            fy = 0.5 * height / math.tan(0.5 * ay)
        if fx is None and fy is None:
            raise InputError(path, f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
        fx = fy if fx is None else fx
        fy = fx if fy is None else fy
        cx = _number(path, where, get("cx"), "cx") if get("cx") is not None else width / 2
        cy = _number(path, where, get("cy"), "cy") if get("cy") is not None else height / 2
        cams.append(_make_camera(path, where, R_c2w=M[:3, :3] @ _GL_TO_CV, center=M[:3, 3].copy(),
                                 fx=fx, fy=fy, cx=cx, cy=cy, width=width, height=height,
                                 name=name))
    return cams


def read_transforms_json(path, frame: str = "transforms") -> list[Camera]:
    """Cameras from a NeRF / instant-ngp / nerfstudio transforms.json (OpenGL axes -> OpenCV).

    frame "transforms": as the file has them; "colmap": nerfstudio's ``applied_transform`` (the 3x4
    matrix ns-process-data applied to the COLMAP world, x_file = A x_colmap + a) undone, so the
    cameras are in the frame of the COLMAP model the file was made from (where a trainer that reads
    that COLMAP model, e.g. INRIA's or gsplat's, puts its Gaussians)."""
    data = _load_json(path)
    if not isinstance(data, dict):
        raise InputError(path, "a transforms.json must hold a JSON object with 'frames'")
    cams = _transforms_cameras(path, data)
    if frame == "transforms":
        return cams
    if frame != "colmap":
        raise ValueError(f"frame must be 'transforms' or 'colmap', not {frame!r}")
    if "applied_transform" not in data:
        raise InputError(path, "no 'applied_transform' (not written by nerfstudio's ns-process-data from a "
                               "COLMAP model): its cameras are already in their own frame")
    M = _matrix(path, "applied_transform", data["applied_transform"], "applied_transform", (3, 4))
    A, a = M[:, :3], M[:, 3]
    s = float(np.cbrt(np.linalg.det(A)))
    if not (s > 0 and np.abs(A.T @ A - s * s * np.eye(3)).max() <= 1e-5 * s * s):
        raise InputError(path, "'applied_transform' is not a rotation (times a scale) plus a translation")
    R = A / s
    out = []
    for c in cams:  # x_colmap = R^T (x_file - a) / s: centre moves, camera-to-world rotation turns by R^T
        R_c2w = c.R.double().numpy().T
        centre = c.center.double().numpy()
        out.append(Camera.from_c2w(torch.from_numpy(R.T @ R_c2w), torch.from_numpy(R.T @ (centre - a) / s),
                                   fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height, name=c.name))
    return out


def transforms_points_path(path) -> Path | None:
    """A nerfstudio transforms.json's ``ply_file_path`` (its SfM points, in the file's frame) when the
    file exists, else None."""
    data = _load_json(path)
    rel = data.get("ply_file_path") if isinstance(data, dict) else None
    if not isinstance(rel, str) or not rel:
        return None
    p = Path(path).parent / rel
    return p if p.is_file() else None


# --------------------------------------------------------------------------------------------
# LLFF poses_bounds.npy
# --------------------------------------------------------------------------------------------
_IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG"}


def _llff_image_names(folder: Path) -> tuple[list[str] | None, Path | None]:
    for name in ("images", "images_2", "images_4", "images_8"):
        d = folder / name
        if d.is_dir():
            names = sorted(p.name for p in d.iterdir() if p.suffix in _IMAGE_EXTS and not p.name.startswith("."))
            if names:
                return names, d
    return None, None


def read_llff_poses(path) -> list[Camera]:
    """Cameras from an LLFF poses_bounds.npy (see the module docstring for the layout)."""
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (ValueError, OSError, EOFError) as e:
        raise InputError(path, f"not a readable .npy array ({e})") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0 or not np.issubdtype(arr.dtype, np.number):
        raise InputError(path, f"an LLFF poses_bounds.npy is an (N, 17) number array, this one is "
                               f"{arr.dtype} {tuple(arr.shape)}")
    arr = arr.astype(np.float64)
    names, folder = _llff_image_names(path.parent)
    if names is not None and len(names) != len(arr):
        raise InputError(path, f"{len(arr)} poses but {len(names)} images in {folder} (LLFF pairs row i with the "
                               f"i-th image in sorted name order)")
    cams = []
    for i, row in enumerate(arr):
        where = f"row {i}" + (f" ({names[i]!r})" if names else "")
        if not np.isfinite(row[:15]).all():
            raise InputError(path, f"{where}: non-finite values")
        P = row[:15].reshape(3, 5)
        H, W, focal = P[:, 4]
        if not (H >= 1 and W >= 1 and abs(H - round(H)) < 1e-3 and abs(W - round(W)) < 1e-3):
            raise InputError(path, f"{where}: image size H={H:g}, W={W:g} is not a positive whole number of pixels")
        R_c2w = np.stack([P[:, 1], P[:, 0], -P[:, 2]], axis=1)  # [down, right, back] -> [right, down, forward]
        w, h = int(round(W)), int(round(H))
        cams.append(_make_camera(path, where, R_c2w=R_c2w, center=P[:, 3].copy(), fx=focal, fy=focal,
                                 cx=w / 2, cy=h / 2, width=w, height=h,
                                 name=names[i] if names else f"image_{i:03d}"))
    return cams


# --------------------------------------------------------------------------------------------
# COLMAP
# --------------------------------------------------------------------------------------------
# model id -> (name, number of parameters); the first parameters are f (or fx fy), cx, cy.
_COLMAP_MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16), 12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4), 16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2),
}
# Why a model is refused (each is parsed, so a file that mixes models still reads).
_REFUSED_BECAUSE = {
    "SIMPLE_DIVISION": "a division-distortion model", "DIVISION": "a division-distortion model",
    "EUCM": "an enhanced unified (omnidirectional) model", "FOV": "a fisheye model",
    "EQUIRECTANGULAR": "a 360-degree spherical camera, which has no pinhole equivalent",
}
_COLMAP_BY_NAME = {name: (mid, n) for mid, (name, n) in _COLMAP_MODELS.items()}
_SINGLE_F = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE",
             "RADIAL_FISHEYE", "SIMPLE_DIVISION", "SIMPLE_FISHEYE"}
_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}


@dataclass(frozen=True)
class ColmapCamera:
    """A COLMAP camera (intrinsics). params are COLMAP's, distortion included."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @property
    def fx(self) -> float:
        return self.params[0]

    @property
    def fy(self) -> float:
        return self.params[0] if self.model in _SINGLE_F else self.params[1]

    @property
    def cx(self) -> float:
        return self.params[1] if self.model in _SINGLE_F else self.params[2]

    @property
    def cy(self) -> float:
        return self.params[2] if self.model in _SINGLE_F else self.params[3]

    @property
    def distortion(self) -> tuple[float, ...]:
        return self.params[3:] if self.model in _SINGLE_F else self.params[4:]


@dataclass(frozen=True)
class ColmapImage:
    """A registered COLMAP image: world-to-camera qvec (w x y z) and tvec."""

    image_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    camera_id: int
    name: str


class _Reader:
    """Bounds-checked little-endian reads from a bytes buffer."""

    def __init__(self, path, data: bytes, what: str):
        self.path, self.data, self.pos, self.what = path, data, 0, what

    def unpack(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise InputError(self.path, f"truncated COLMAP {self.what}: needs at least "
                                        f"{self.pos + size} bytes, found {len(self.data)}")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError(self.path, f"truncated COLMAP {self.what}: unterminated image name")
        s = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return s

    def skip(self, n: int):
        if self.pos + n > len(self.data):
            raise InputError(self.path, f"truncated COLMAP {self.what}: needs at least "
                                        f"{self.pos + n} bytes, found {len(self.data)}")
        self.pos += n


def _read_bytes(path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None


def _read_lines(path) -> list[tuple[int, list[str]]]:
    """Non-empty, non-comment lines as (line number, words)."""
    try:
        text = _read_bytes(path).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, "not a COLMAP text file (not UTF-8)") from None
    return [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines())
            if ln.strip() and not ln.lstrip().startswith("#")]


def _colmap_camera(path, cid, model, width, height, params, where) -> ColmapCamera:
    if any(not math.isfinite(p) for p in params):
        raise InputError(path, f"{where}: non-finite camera parameters {list(params)}")
    if width <= 0 or height <= 0:
        raise InputError(path, f"{where}: image size {width}x{height} is not positive")
    return ColmapCamera(int(cid), model, int(width), int(height), tuple(float(p) for p in params))


def read_colmap_cameras_bin(path) -> dict[int, ColmapCamera]:
    """COLMAP cameras.bin -> {camera_id: ColmapCamera}."""
    r = _Reader(path, _read_bytes(path), "cameras.bin")
    (num,) = r.unpack("Q")
    if num > len(r.data) // 24:
        raise InputError(path, f"truncated or not a COLMAP cameras.bin: claims {num} cameras in "
                               f"{len(r.data)} bytes")
    cams = {}
    for _ in range(num):
        cid, mid, width, height = r.unpack("iiQQ")
        if mid not in _COLMAP_MODELS:
            raise InputError(path, f"camera {cid}: unknown COLMAP camera model id {mid}")
        name, nparams = _COLMAP_MODELS[mid]
        params = r.unpack("d" * nparams)
        cams[cid] = _colmap_camera(path, cid, name, width, height, params, f"camera {cid}")
    return cams


def read_colmap_cameras_txt(path) -> dict[int, ColmapCamera]:
    """COLMAP cameras.txt -> {camera_id: ColmapCamera}."""
    cams = {}
    for lineno, words in _read_lines(path):
        where = f"line {lineno}"
        if len(words) < 4:
            raise InputError(path, f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
        model = words[1].upper()
        if model not in _COLMAP_BY_NAME:
            raise InputError(path, f"{where}: unknown COLMAP camera model {words[1]!r}")
        nparams = _COLMAP_BY_NAME[model][1]
        if len(words) != 4 + nparams:
            raise InputError(path, f"{where}: {model} needs {nparams} parameters, found "
                                   f"{len(words) - 4}")
        try:
            cid, width, height = int(words[0]), int(words[2]), int(words[3])
            params = [float(x) for x in words[4:]]
        except ValueError:
            raise InputError(path, f"{where}: bad number in {' '.join(words)!r}") from None
        cams[cid] = _colmap_camera(path, cid, model, width, height, params, f"camera {cid}")
    return cams


def read_colmap_images_bin(path) -> list[ColmapImage]:
    """COLMAP images.bin -> registered images (file order); the 2D points are skipped."""
    r = _Reader(path, _read_bytes(path), "images.bin")
    (num,) = r.unpack("Q")
    if num > len(r.data) // 64:
        raise InputError(path, f"truncated or not a COLMAP images.bin: claims {num} images in "
                               f"{len(r.data)} bytes")
    images = []
    for _ in range(num):
        image_id, qw, qx, qy, qz, tx, ty, tz, cid = r.unpack("idddddddi")
        name = r.cstring()
        (npts,) = r.unpack("Q")
        r.skip(24 * npts)
        images.append(ColmapImage(image_id, (qw, qx, qy, qz), (tx, ty, tz), cid, name))
    return images


def read_colmap_images_txt(path) -> list[ColmapImage]:
    """COLMAP images.txt -> registered images (file order)."""
    try:
        text = _read_bytes(path).decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(path, "not a COLMAP text file (not UTF-8)") from None
    lines = text.splitlines()
    images = []
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        words = line.split()
        where = f"line {i}"
        if len(words) < 10:
            raise InputError(path, f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID "
                                   f"NAME'")
        try:
            image_id = int(words[0])
            q = tuple(float(x) for x in words[1:5])
            t = tuple(float(x) for x in words[5:8])
            cid = int(words[8])
        except ValueError:
            raise InputError(path, f"{where}: bad number in {line[:80]!r}") from None
        images.append(ColmapImage(image_id, q, t, cid, " ".join(words[9:])))
        i += 1  # the POINTS2D line that follows every image line (possibly empty)
    return images


def _qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _find_colmap(path: Path) -> tuple[Path, Path] | None:
    """(cameras file, images file) in a directory, .bin preferred, sparse/0 and sparse searched."""
    for d in (path, path / "sparse" / "0", path / "sparse"):
        for ext in (".bin", ".txt"):
            c, i = d / f"cameras{ext}", d / f"images{ext}"
            if c.is_file() and i.is_file():
                return c, i
    return None


def read_colmap_model(path) -> list[Camera]:
    """Cameras of a COLMAP sparse model (a directory or its cameras/images file), by name."""
    path = Path(path)
    if path.is_dir():
        found = _find_colmap(path)
        if found is None:
            raise InputError(path, "no COLMAP model here (needs cameras.bin + images.bin or "
                                   "cameras.txt + images.txt)")
        cam_file, img_file = found
    else:
        ext = path.suffix.lower()
        cam_file, img_file = path.with_name(f"cameras{ext}"), path.with_name(f"images{ext}")
        for f in (cam_file, img_file):
            if not f.is_file():
                raise InputError(path, f"COLMAP {f.name} is missing next to it (poses are in "
                                       f"images{ext}, intrinsics in cameras{ext})")
    if cam_file.suffix == ".bin":
        intr, images = read_colmap_cameras_bin(cam_file), read_colmap_images_bin(img_file)
    else:
        intr, images = read_colmap_cameras_txt(cam_file), read_colmap_images_txt(img_file)
    if not images:
        raise InputError(img_file, "the COLMAP model has no registered images")
    cams = []
    for im in sorted(images, key=lambda im: im.name):
        where = f"image {im.image_id} ({im.name!r})"
        if im.camera_id not in intr:
            raise InputError(img_file, f"{where}: camera {im.camera_id} is not in "
                                       f"{cam_file.name}")
        c = intr[im.camera_id]
        if c.model not in _PINHOLE_LIKE:
            why = _REFUSED_BECAUSE.get(c.model, "a fisheye model" if "FISHEYE" in c.model else "not pinhole-like")
            fix = ("; photoreg renders pinhole cameras only" if c.model == "EQUIRECTANGULAR" else
                   " (undistort the images first, e.g. colmap image_undistorter, which writes PINHOLE cameras)")
            raise InputError(cam_file, f"camera {c.camera_id}: COLMAP camera model {c.model} "
                                       f"(id {_COLMAP_BY_NAME[c.model][0]}, {why}) is not supported{fix}")
        q = np.array(im.qvec, dtype=np.float64)
        t = np.array(im.tvec, dtype=np.float64)
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise InputError(img_file, f"{where}: non-finite pose")
        qn = math.hypot(*q)
        if not 1e-12 < qn < math.inf:
            raise InputError(img_file, f"{where}: zero or overflowing quaternion")
        R = _qvec_to_rotmat(q / qn)  # world-to-camera
        with np.errstate(all="ignore"):
            center = -R.T @ t
        cams.append(_make_camera(img_file, where, R_c2w=R.T.copy(), center=center, fx=c.fx,
                                 fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height,
                                 name=im.name))
    return cams


def read_colmap_points3d(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """COLMAP points3D.bin / points3D.txt -> xyz (N, 3) float64, rgb (N, 3) uint8, error (N,)."""
    path = Path(path)
    xyz, rgb, err = [], [], []
    if path.suffix.lower() == ".bin":
        r = _Reader(path, _read_bytes(path), "points3D.bin")
        (num,) = r.unpack("Q")
        if num > len(r.data) // 43:
            raise InputError(path, f"truncated or not a COLMAP points3D.bin: claims {num} points "
                                   f"in {len(r.data)} bytes")
        for _ in range(num):
            _, x, y, z, cr, cg, cb, e, track = r.unpack("QdddBBBdQ")
            r.skip(8 * track)
            xyz.append((x, y, z))
            rgb.append((cr, cg, cb))
            err.append(e)
    else:
        for lineno, words in _read_lines(path):
            if len(words) < 8:
                raise InputError(path, f"line {lineno}: expected 'POINT3D_ID X Y Z R G B ERROR "
                                       f"TRACK...'")
            try:
                xyz.append(tuple(float(v) for v in words[1:4]))
                rgb.append(tuple(int(v) for v in words[4:7]))
                err.append(float(words[7]))
            except ValueError:
                raise InputError(path, f"line {lineno}: bad number") from None
    return (np.array(xyz, dtype=np.float64).reshape(-1, 3),
            np.array(rgb, dtype=np.uint8).reshape(-1, 3), np.array(err, dtype=np.float64))


# --------------------------------------------------------------------------------------------
# nerfstudio output directories
# --------------------------------------------------------------------------------------------
_NS_DATA = re.compile(r"^(\s*)data:\s*(?:&\S+\s*)?!!python/object/apply:pathlib\.\w*Path\s*\n((?:\1- .*\n)+)",
                      re.MULTILINE)


def _nerfstudio_data_path(out_dir: Path) -> Path:
    """transforms.json of the data a nerfstudio run trained on (config.yml's `data:` path)."""
    cfg = out_dir / "config.yml"
    if not cfg.is_file():
        if (out_dir / "transforms.json").is_file():  # copied beside dataparser_transforms.json by the user
            return out_dir / "transforms.json"
        raise InputError(out_dir, "nerfstudio output without config.yml or transforms.json: copy the data's "
                                  "transforms.json beside dataparser_transforms.json")
    try:
        m = _NS_DATA.search(cfg.read_text(encoding="utf-8", errors="replace") + "\n")
    except OSError as e:
        raise InputError(cfg, f"cannot read: {e.strerror or e}") from None
    if m is None:
        raise InputError(cfg, "no 'data:' path in this nerfstudio config")
    parts = [line.strip()[2:].strip().strip("'\"") for line in m.group(2).splitlines() if line.strip()]
    data = Path(*parts)
    # relative paths are relative to where ns-train ran: outputs/<experiment>/<method>/<timestamp>/
    candidates = [data] if data.is_absolute() else [Path.cwd() / data] + [a / data for a in out_dir.resolve().parents]
    for c in candidates:
        t = c / "transforms.json" if c.is_dir() else c
        if t.is_file() and t.suffix.lower() == ".json":
            return t
    raise InputError(cfg, f"the data it names ({data}) has no transforms.json here")


def read_nerfstudio_output(path) -> list[Camera]:
    """Cameras of a nerfstudio run in the frame of the model it exports (ns-export gaussian-splat).

    nerfstudio trains in a normalised frame x' = scale * (T x) (dataparser_transforms.json: 3x4
    `transform` T, `scale`); the exported splat is in that frame, transforms.json in the original."""
    from ..geometry.sim3 import Sim3

    p = Path(path)
    out_dir = p if p.is_dir() else p.parent
    dp_path = p if p.is_file() else out_dir / "dataparser_transforms.json"
    dp = _load_json(dp_path)
    if not isinstance(dp, dict) or "transform" not in dp or "scale" not in dp:
        raise InputError(dp_path, "expected nerfstudio's {'transform': 3x4, 'scale': s}")
    try:
        T = np.array(dp["transform"], dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(dp_path, "'transform' must be a 3x4 (or 4x4) matrix of numbers") from None
    if T.shape not in ((3, 4), (4, 4)) or not np.isfinite(T).all():
        raise InputError(dp_path, f"'transform' must be a finite 3x4 (or 4x4) matrix, got shape {T.shape}")
    scale = _number(dp_path, "dataparser", dp["scale"], "scale")
    if scale <= 0:
        raise InputError(dp_path, f"'scale' must be positive, got {scale}")
    _check_rotation(dp_path, "dataparser", T[:3, :3], "transform rotation")
    cams = read_cameras(_nerfstudio_data_path(out_dir))
    S = Sim3(torch.tensor(scale, dtype=torch.float64), torch.from_numpy(T[:3, :3].copy()),
             torch.from_numpy(scale * T[:3, 3]))
    return [S.apply_to_camera(c) for c in cams]


# --------------------------------------------------------------------------------------------
# auto-detection
# --------------------------------------------------------------------------------------------
def read_cameras(path) -> list[Camera]:
    """Cameras from an INRIA cameras.json, a transforms.json, a COLMAP model or a nerfstudio output
    directory (auto-detected)."""
    p = Path(path)
    if p.is_dir():
        if (p / "dataparser_transforms.json").is_file():
            return read_nerfstudio_output(p)
        if _find_colmap(p) is not None:
            return read_colmap_model(p)
        for name in ("cameras.json", "transforms.json", "poses_bounds.npy"):
            if (p / name).is_file():
                return read_cameras(p / name)
        raise InputError(p, "no cameras found in this directory (looked for cameras.json, "
                            "transforms.json, a COLMAP model: cameras.bin + images.bin or "
                            "cameras.txt + images.txt, also under sparse/0, and LLFF poses_bounds.npy)")
    if not p.exists():
        raise InputError(p, "no such file or directory")
    if p.suffix.lower() == ".json":
        data = _load_json(p)
        if isinstance(data, list):
            return _inria_cameras(p, data)
        if isinstance(data, dict) and "frames" in data:
            return _transforms_cameras(p, data)
        if isinstance(data, dict) and "transform" in data and "scale" in data:
            return read_nerfstudio_output(p)
        raise InputError(p, "unknown camera JSON format (expected an INRIA cameras.json list or "
                            "a transforms.json object with 'frames')")
    if p.suffix.lower() in (".bin", ".txt") and p.stem.lower() in ("cameras", "images"):
        return read_colmap_model(p)
    if p.suffix.lower() == ".npy":
        return read_llff_poses(p)
    raise InputError(p, "unknown camera file format (supported: INRIA cameras.json, "
                        "transforms.json, COLMAP cameras/images .bin or .txt, LLFF poses_bounds.npy)")
