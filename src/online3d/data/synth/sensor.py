"""Sensor model of SynthRooms: depth noise and holes, colour noise, pose jitter.

Depth (a Kinect / Structure-sensor-like model): Gaussian noise with standard deviation
``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` metres; no measurement (0) closer than ``min_depth``,
beyond ``max_depth``, where the surface is seen at a grazing angle (incidence above
``grazing_deg``), on surfaces the sensor cannot see well (glass; per-material probability),
on some pixels at depth discontinuities, and on a small random fraction of pixels.
Colour: per-frame exposure gain, mild vignetting and pixel noise. Pose jitter perturbs the
*written* pose by a random rotation and translation (std ``pose_jitter`` radians / metres).

Sensor profiles (:data:`SENSOR_PROFILES`, ``online3d synth --sensor``): ``kinect`` is the model
above; ``structured-light`` and ``stereo`` replace its Gaussian depth noise by noise and
quantisation in *inverse* depth (a disparity sensor: the depth error grows as z^2 and depth
comes in steps), and add what such sensors lose: occlusion shadows beside foreground edges
(the pixels one camera sees and the projector or second camera does not), blob-shaped holes
(absorbing, dark or untextured patches) and per-frame white balance, gamma and brightness
changes. ``structured-light`` is PrimeSense / Kinect v1-like (baseline 7.5 cm, disparity
steps of 1/8 pixel over f b = 43.5 pixel metres: 1.2 cm steps at 2 m); ``stereo`` RealSense
D435-like (baseline 5 cm, 0.08 pixel subpixel noise over f b = 22.4 pixel metres: 1.4 cm at
2 m, steps of 1/32 pixel). These are approximations to the published error models, not
calibrations of a device.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SensorModel:
    """Parameters of the depth / colour / pose noise (see the module docstring)."""

    depth_noise: bool = True
    dropout: bool = True
    min_depth: float = 0.3
    max_depth: float = 5.0
    grazing_deg: float = 78.0
    dropout_rate: float = 0.01
    edge_dropout: float = 0.4
    rgb_noise: float = 2.0
    pose_jitter: float = 0.0
    inverse_sigma: float = 0.0
    inverse_step: float = 0.0
    shadow_baseline: float = 0.0
    blob_rate: float = 0.0
    blob_radius: float = 0.0
    color_jitter: float = 0.0

    @property
    def disparity(self) -> bool:
        """Depth noise in inverse depth (a disparity sensor) instead of Gaussian in depth."""
        return self.inverse_sigma > 0 or self.inverse_step > 0


#: Named sensor profiles: the extra :class:`SensorModel` fields each sets (see the module
#: docstring). ``kinect`` is the default model; the others are disparity sensors.
SENSOR_PROFILES: dict[str, dict[str, float]] = {
    "kinect": {},
    "structured-light": {
        "inverse_sigma": 0.0015, "inverse_step": 0.125 / 43.5, "shadow_baseline": 0.075,
        "blob_rate": 3.0, "blob_radius": 0.04, "color_jitter": 1.0,
    },
    "stereo": {
        "inverse_sigma": 0.08 / 22.4, "inverse_step": (1 / 32) / 22.4, "shadow_baseline": 0.05,
        "blob_rate": 6.0, "blob_radius": 0.05, "color_jitter": 1.0,
    },
}  # fmt: skip


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Depth noise standard deviation (metres) at depth ``z`` (metres)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def measure_depth(
    depth: np.ndarray,
    cos_incidence: np.ndarray,
    surface_dropout: np.ndarray,
    rng: np.random.Generator,
    model: SensorModel,
    fx: float = 0.0,
    profile_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Noisy depth image from the exact one.

    Args:
        depth: (H, W) float32 exact depth, metres (0 = nothing hit).
        cos_incidence: (H, W) cosine between the viewing ray and the surface normal.
        surface_dropout: (H, W) probability of no return of the surface seen at each pixel.
        rng: the frame's generator.
        model: the sensor parameters.
        fx: focal length in pixels (for the occlusion shadows of a disparity profile).
        profile_rng: a second generator for what a profile adds (disparity noise, holes), so
            the ``kinect`` streams do not change with them; default ``rng``.

    Returns:
        (H, W) float32 metres, 0 = no measurement.
    """
    z = depth.astype(np.float64)
    valid = z > 0
    noise = rng.standard_normal(z.shape)  # always drawn, so streams do not depend on switches
    u = rng.random((4,) + z.shape)
    extra = rng if profile_rng is None else profile_rng
    if model.depth_noise and model.disparity:
        z = disparity_depth(depth, extra, model)
    elif model.depth_noise:
        z = z + noise * depth_sigma(z)
    if model.dropout and model.shadow_baseline > 0 and fx > 0:
        valid &= ~occlusion_shadow(depth, fx, model.shadow_baseline)
    if model.dropout and model.blob_rate > 0:
        valid &= ~blob_holes(z.shape, extra, model.blob_rate, model.blob_radius)
    if model.dropout:
        valid &= (depth >= model.min_depth) & (depth <= model.max_depth)
        valid &= cos_incidence >= np.cos(np.radians(model.grazing_deg))
        valid &= u[0] >= model.dropout_rate
        valid &= u[1] >= surface_dropout
        valid &= ~(_depth_edges(depth) & (u[2] < model.edge_dropout))
    return np.where(valid, z, 0.0).astype(np.float32)


def disparity_depth(depth: np.ndarray, rng: np.random.Generator, model: SensorModel) -> np.ndarray:
    """Depth measured through its inverse: ``w = 1 / z`` plus Gaussian noise of std
    ``model.inverse_sigma`` (1/m), rounded to steps of ``model.inverse_step`` (1/m, 0 = no
    rounding), back to depth. So the error and the step grow as z^2 (``dz ~ z^2 dw``).

    Args:
        depth: (H, W) exact depth, metres (0 = nothing hit; stays 0).

    Returns:
        (H, W) float64 metres.
    """
    z = np.asarray(depth, dtype=np.float64)
    hit = z > 0
    w = np.where(hit, 1.0 / np.where(hit, z, 1.0), 0.0)
    w = w + rng.standard_normal(z.shape) * model.inverse_sigma
    if model.inverse_step > 0:
        w = np.maximum(np.rint(w / model.inverse_step), 1.0) * model.inverse_step
    return np.where(hit & (w > 0), 1.0 / np.maximum(w, 1e-9), 0.0)


def occlusion_shadow(depth: np.ndarray, fx: float, baseline: float) -> np.ndarray:
    """(H, W) bool: pixels the second view (projector or second camera, ``baseline`` metres
    to the right) cannot see because a nearer surface hides them.

    A pixel at inverse depth ``w`` is hidden when a pixel ``s`` columns to its right has
    inverse depth at least ``w + s / (fx * baseline)``: the band left of every foreground
    edge, ``fx b (1/z_near - 1/z_far)`` pixels wide.

    Args:
        depth: (H, W) exact depth, metres (0 = nothing hit).
        fx: focal length, pixels of this image.
        baseline: metres.
    """
    z = np.asarray(depth, dtype=np.float64)
    w = np.where(z > 0, 1.0 / np.where(z > 0, z, 1.0), 0.0)
    fb = fx * baseline
    if fb <= 0:
        return np.zeros(z.shape, dtype=bool)
    reach = int(np.ceil(fb * float(w.max())))  # no inverse-depth gap exceeds max(w)
    out = np.zeros(z.shape, dtype=bool)
    for s in range(1, min(reach, z.shape[1] - 1) + 1):
        out[:, :-s] |= w[:, s:] - w[:, :-s] >= s / fb
    return out & (z > 0)


def blob_holes(
    shape: tuple[int, int], rng: np.random.Generator, rate: float, radius: float
) -> np.ndarray:
    """(H, W) bool: a Poisson(``rate``) number of elliptic holes, each with semi-axes drawn
    in ``(0.3 .. 1) * radius * W`` pixels and a random orientation."""
    h, w = shape
    out = np.zeros(shape, dtype=bool)
    n = int(rng.poisson(rate)) if rate > 0 else 0
    if n == 0:
        return out
    v, u = np.mgrid[0:h, 0:w]
    for _ in range(n):
        cu, cv = rng.uniform(0, w), rng.uniform(0, h)
        a, b = rng.uniform(0.3, 1.0, size=2) * radius * w
        t = rng.uniform(0, np.pi)
        du, dv = u - cu, v - cv
        x = du * np.cos(t) + dv * np.sin(t)
        y = -du * np.sin(t) + dv * np.cos(t)
        out |= (x / a) ** 2 + (y / b) ** 2 <= 1.0
    return out


def jitter_color(rgb: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """(H, W, 3) uint8 with a per-frame white balance (channel gains, std 0.06 * strength),
    gamma (log std 0.15 * strength) and brightness (std 0.08 * strength) change."""
    if strength <= 0:
        return rgb
    x = rgb.astype(np.float64) / 255.0
    gains = 1.0 + rng.standard_normal(3) * 0.06 * strength
    gamma = np.exp(rng.standard_normal() * 0.15 * strength)
    bright = 1.0 + rng.standard_normal() * 0.08 * strength
    x = np.clip(x * gains * bright, 0.0, 1.0) ** gamma
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def _depth_edges(depth: np.ndarray, rel: float = 0.06) -> np.ndarray:
    """(H, W) bool: pixels next to a depth jump larger than ``rel`` of their depth."""
    z = depth.astype(np.float64)
    edge = np.zeros(z.shape, dtype=bool)
    dh = np.abs(np.diff(z, axis=1)) > rel * np.maximum(z[:, 1:], z[:, :-1])
    dv = np.abs(np.diff(z, axis=0)) > rel * np.maximum(z[1:], z[:-1])
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    edge[1:] |= dv
    edge[:-1] |= dv
    return edge


def camera_rgb(linear: np.ndarray, rng: np.random.Generator, model: SensorModel) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1] -> uint8 with exposure gain, vignetting and noise."""
    h, w = linear.shape[:2]
    gain = rng.uniform(0.94, 1.06)
    v, u = np.mgrid[0:h, 0:w]
    r2 = ((u - w / 2) / (w / 2)) ** 2 + ((v - h / 2) / (h / 2)) ** 2
    vig = 1.0 - 0.08 * r2
    img = linear * (gain * vig)[..., None] * 255.0
    img = img + rng.standard_normal(img.shape) * model.rgb_noise
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def jitter_pose(T: np.ndarray, rng: np.random.Generator, sigma: float) -> np.ndarray:
    """Right-multiply a 4x4 pose by a random rigid motion (rotation vector and translation
    drawn with std ``sigma`` radians / metres); sigma 0 returns a copy."""
    out = np.array(T, dtype=np.float64)
    w = rng.standard_normal(3) * sigma
    t = rng.standard_normal(3) * sigma
    if sigma <= 0:
        return out
    theta = float(np.linalg.norm(w))
    k = w / theta if theta > 0 else np.zeros(3)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * Kx @ Kx
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = t
    return out @ D
