"""Model and camera file formats."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..model import GaussianModel
from .cameras import read_cameras, read_colmap_cameras_bin, read_colmap_points3d, write_cameras_json
from .ply import read_ply, read_ply_vertices, write_ply

__all__ = [
    "read_ply", "write_ply", "read_ply_vertices", "read_cameras", "write_cameras_json",
    "read_colmap_cameras_bin", "read_colmap_points3d", "load_model", "save_model",
    "MODEL_FORMATS",
]

MODEL_FORMATS = {".ply": (read_ply, write_ply)}


def _format(path) -> tuple:
    ext = Path(path).suffix.lower()
    if ext not in MODEL_FORMATS:
        shown = ext or "(no extension)"
        supported = ", ".join(MODEL_FORMATS)
        raise InputError(path, f"unsupported model format '{shown}' (supported: {supported})")
    return MODEL_FORMATS[ext]


def load_model(path) -> GaussianModel:
    """Read a Gaussian model, choosing the format from the file extension."""
    return _format(path)[0](path)


def save_model(model: GaussianModel, path) -> None:
    """Write a Gaussian model, choosing the format from the file extension."""
    _format(path)[1](model, path)
