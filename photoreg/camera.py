"""Pinhole cameras in the OpenCV convention (x right, y down, z forward)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    R, t: world-to-camera, x_cam = R @ x_world + t  (float64 tensors, (3, 3) and (3,)).
    fx, fy, cx, cy: intrinsics in pixels; the centre of pixel (row i, col j) is (j + 0.5, i + 0.5).
    width, height: image size in pixels.
    """

    R: torch.Tensor
    t: torch.Tensor
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    name: str = ""

    def __post_init__(self):
        object.__setattr__(self, "R", torch.as_tensor(self.R, dtype=torch.float64))
        object.__setattr__(self, "t", torch.as_tensor(self.t, dtype=torch.float64))
        if self.R.shape != (3, 3) or self.t.shape != (3,):
            raise ValueError("camera R must be 3x3 and t a 3-vector")

    # --- constructors ------------------------------------------------------
    @classmethod
    def from_c2w(cls, R_c2w, center, **intrinsics) -> "Camera":
        """From a camera-to-world rotation (OpenCV axes) and the camera centre."""
        R_c2w = torch.as_tensor(R_c2w, dtype=torch.float64)
        center = torch.as_tensor(center, dtype=torch.float64)
        R = R_c2w.T.contiguous()
        return cls(R=R, t=-R @ center, **intrinsics)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), *, fov_deg=60.0, width=256, height=256, name=""):
        """A camera at `eye` looking at `target`; `up` is the world direction shown at the top."""
        eye = torch.as_tensor(eye, dtype=torch.float64)
        target = torch.as_tensor(target, dtype=torch.float64)
        up = torch.as_tensor(up, dtype=torch.float64)
        z = target - eye
        z = z / z.norm()
        x = torch.linalg.cross(z, up)  # right = forward x up, so `up` appears at the top (y is down)
        if x.norm() < 1e-9:  # looking along up: pick any perpendicular
            x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        R_c2w = torch.stack([x, y, z], dim=1)
        f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
        return cls.from_c2w(R_c2w, eye, fx=f, fy=f, cx=width / 2, cy=height / 2,
                            width=width, height=height, name=name)

    # --- derived quantities -------------------------------------------------
    @property
    def center(self) -> torch.Tensor:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def R_c2w(self) -> torch.Tensor:
        return self.R.T

    @property
    def K(self) -> torch.Tensor:
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )

    @property
    def world_to_camera(self) -> torch.Tensor:
        """4x4 world-to-camera matrix."""
        m = torch.eye(4, dtype=torch.float64)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    def resized(self, width: int, height: int | None = None) -> "Camera":
        """The same camera at another image size (intrinsics scaled)."""
        if height is None:
            height = max(1, round(self.height * width / self.width))
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                       width=int(width), height=int(height))

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World points (N, 3) -> pixel coordinates (N, 2) and camera depth z (N,)."""
        pc = points.to(torch.float64) @ self.R.T + self.t
        z = pc[:, 2]
        uv = torch.stack([self.fx * pc[:, 0] / z + self.cx, self.fy * pc[:, 1] / z + self.cy], dim=1)
        return uv, z

    def unproject(self, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Pixel coordinates (N, 2) with camera depth z (N,) -> world points (N, 3)."""
        uv = uv.to(torch.float64)
        depth = depth.to(torch.float64)
        x = (uv[:, 0] - self.cx) / self.fx * depth
        y = (uv[:, 1] - self.cy) / self.fy * depth
        pc = torch.stack([x, y, depth], dim=1)
        return (pc - self.t) @ self.R

    def __repr__(self) -> str:
        c = self.center.tolist()
        return (f"Camera({self.name!r}, {self.width}x{self.height}, f=({self.fx:.1f},{self.fy:.1f}), "
                f"center=({c[0]:.3f},{c[1]:.3f},{c[2]:.3f}))")
