"""Intrinsics, lens distortion, camera profiles and undistortion.

Pixel convention (OpenCV): pixel ``(u, v)`` has its centre at integer coordinates; the image spans
``[-0.5, W-0.5] x [-0.5, H-0.5]``. Camera frame: x right, y down, z forward (metres or model units).

Distortion model: COLMAP ``RADIAL`` — normalised coordinates ``(x, y)`` map to
``(x, y) * (1 + k1 r² + k2 r⁴)``, ``r² = x² + y²``, then ``u = fx x_d + cx``. With k1 = k2 = 0 it is a
plain pinhole.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Camera:
    """A camera at one image size. ``K`` is for exactly ``width x height`` pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    name: str = ""

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_pinhole(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0

    @property
    def model(self) -> str:
        return "PINHOLE" if self.is_pinhole else "RADIAL"

    def scaled(self, width: int, height: int) -> Camera:
        """The same lens at another image size (a resize of the whole frame; pixel centres kept)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self, width=width, height=height, fx=self.fx * sx, fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5, cy=(self.cy + 0.5) * sy - 0.5,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> Camera:
        """The camera of the sub-image ``[y0:y0+height, x0:x0+width]``."""
        return replace(self, width=width, height=height, cx=self.cx - x0, cy=self.cy - y0)

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted -> normalised distorted coordinates."""
        r2 = x * x + y * y
        f = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        return x * f, y * f

    def undistort_normalized(self, xd: np.ndarray, yd: np.ndarray, iterations: int = 20):
        """Normalised distorted -> undistorted coordinates (Newton on the radius)."""
        rd = np.sqrt(xd * xd + yd * yd)
        r = rd.copy()
        for _ in range(iterations):
            r2 = r * r
            g = r * (1.0 + self.k1 * r2 + self.k2 * r2 * r2) - rd
            dg = 1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 * r2
            r = r - g / dg
        scale = np.where(rd > 1e-12, r / np.maximum(rd, 1e-12), 1.0)
        return xd * scale, yd * scale

    def pixel_rays(self) -> np.ndarray:
        """Ray of every pixel centre in the camera frame, ``(H, W, 3)`` float32 with z = 1, so a
        point at depth ``d`` along pixel (v, u) is ``d * rays[v, u]``."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        xd = (u - self.cx) / self.fx
        yd = (v - self.cy) / self.fy
        x, y = self.undistort_normalized(xd, yd)
        return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(N, 3)`` -> pixel coordinates ``(N, 2)`` (with distortion)."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        xd, yd = self.distort(p[:, 0] / z, p[:, 1] / z)
        return np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)

    def rectified(self, width: int | None = None, height: int | None = None) -> Camera:
        """A pinhole camera that sees the same field along the image's centre lines.

        The focal length is chosen so the midpoints of the left/right and top/bottom edges map to
        the edges of the output; for a pinhole input this is the same camera, resized.
        """
        width = width or self.width
        height = height or self.height
        if self.is_pinhole:
            return self.scaled(width, height)
        xl, _ = self.undistort_normalized(np.array([(-0.5 - self.cx) / self.fx]), np.array([0.0]))
        xr, _ = self.undistort_normalized(np.array([(self.width - 0.5 - self.cx) / self.fx]), np.array([0.0]))
        _, yt = self.undistort_normalized(np.array([0.0]), np.array([(-0.5 - self.cy) / self.fy]))
        _, yb = self.undistort_normalized(np.array([0.0]), np.array([(self.height - 0.5 - self.cy) / self.fy]))
        fx = width / float(xr[0] - xl[0])
        fy = height / float(yb[0] - yt[0])
        return Camera(width, height, fx, fy, -0.5 - fx * float(xl[0]), -0.5 - fy * float(yt[0]),
                      name=f"{self.name} rectified".strip())

    def rectify_maps(self, target: Camera) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps (float32 ``(H, W)`` each) that resample this camera's image into the
        pinhole ``target`` camera (undistortion and resize in one pass)."""
        u, v = np.meshgrid(np.arange(target.width, dtype=np.float64), np.arange(target.height, dtype=np.float64))
        x = (u - target.cx) / target.fx
        y = (v - target.cy) / target.fy
        xd, yd = self.distort(x, y)
        return (self.fx * xd + self.cx).astype(np.float32), (self.fy * yd + self.cy).astype(np.float32)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model
        d["K"] = self.K.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        try:
            if "fx" not in d and "K" in d:
                K = np.asarray(d["K"], dtype=np.float64)
                d = {**d, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
            return cls(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]),
                       float(d["cy"]), float(d.get("k1", 0.0)), float(d.get("k2", 0.0)), str(d.get("name", "")))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"camera description is incomplete or malformed ({e})",
                             "give width, height, fx, fy, cx, cy and optionally k1, k2") from None

    @classmethod
    def from_json(cls, path: str | Path) -> Camera:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"camera file not found: {path}", "check the --camera path") from None
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"camera file {path} is not readable JSON ({e})", "fix or regenerate it") from None
        return cls.from_dict(d)


# COLMAP reports the image centre at (W/2, H/2) with pixel corners at integers; OpenCV's centre is
# half a pixel less, which is what Camera stores.
PROFILES: dict[str, Camera] = {
    # GoPro HERO10 Black, Linear, in its underwater housing (COLMAP RADIAL, 0.78 px reprojection).
    "hero10-linear-housing": Camera(1920, 1080, 1243.63, 1243.63, 959.5, 539.5, 0.36223, 0.24770,
                                    "GoPro HERO10 Linear, underwater housing"),
    # The same lens rectified to a pinhole (what a COLMAP undistortion gives).
    "hero10-linear-housing-rectified": Camera(1920, 1080, 1562.99, 1562.99, 959.5, 539.5, 0.0, 0.0,
                                              "GoPro HERO10 Linear, underwater housing, rectified"),
    # DeepReefMap v1 fed its SfM net 608x352 frames with these intrinsics.
    "deepreefmap-608x352": Camera(608, 352, 317.0, 327.0, 304.0, 176.0, 0.0, 0.0, "DeepReefMap v1 SfM input"),
}


def profile(name: str) -> Camera:
    try:
        return PROFILES[name]
    except KeyError:
        raise InputError(f"unknown camera profile '{name}'",
                         f"use one of: {', '.join(sorted(PROFILES))}, or --camera FILE.json") from None


class FrameAdapter:
    """Turn video frames into a model's input: undistort (when the lens has distortion) and resize to
    ``size`` = (W, H), anti-aliased. ``camera`` is the pinhole camera of the result.

    Training (export/) and the runtime use this same class, so the network sees the same pixels.
    A large downscale goes through an intermediate rectified image of about twice the output size,
    so that the final INTER_AREA resize averages instead of skipping pixels.
    """

    def __init__(self, source: Camera, size: tuple[int, int]):
        import cv2  # noqa: F401  (imported here: camera maths stays usable without OpenCV)

        W, H = size
        self.source = source
        rect = source.rectified()
        self.camera = rect.scaled(W, H)
        self.maps = None
        if not source.is_pinhole:
            mid = rect.scaled(min(source.width, 2 * W), min(source.height, 2 * H))
            self.maps = source.rectify_maps(mid)
        self.size = (W, H)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        import cv2

        if rgb.shape[1] != self.source.width or rgb.shape[0] != self.source.height:
            raise InputError(f"frame is {rgb.shape[1]}x{rgb.shape[0]}, the camera is "
                             f"{self.source.width}x{self.source.height}", "check --camera against the video")
        if self.maps is not None:
            rgb = cv2.remap(rgb, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if (rgb.shape[1], rgb.shape[0]) != self.size:
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
        return rgb
