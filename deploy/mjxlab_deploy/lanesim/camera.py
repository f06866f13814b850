"""The EyeBot's camera as a ground-plane ray caster, written once for numpy and jax.numpy.

Every function takes the array namespace `xp` (numpy or jax.numpy), so training (JAX, thousands
of robots) and the robot-side simulator (numpy, one robot) render the same pixels from the same
code. A pixel's ray leaves a pinhole camera mounted on the robot, meets the floor, and samples the
floor texture at the mip level that matches the pixel's footprint (trilinear filtering), then the
photometric model (exposure, gamma, vignetting, blur, sensor noise, 8-bit quantisation) applies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .raster import FloorTexture

# The EyeBot camera at QQVGA: the gray frame the robot captures, the simulator renders and
# every lane policy takes (contract lane-v1).
FRAME_HEIGHT, FRAME_WIDTH = 120, 160


@dataclass(frozen=True)
class CameraSpec:
    width: int = FRAME_WIDTH
    height: int = FRAME_HEIGHT
    hfov_deg: float = 120.0
    mount_height_mm: float = 110.0
    mount_forward_mm: float = 60.0  # ahead of the axle midpoint
    pitch_deg: float = 32.0  # downwards
    background: float = 0.55  # walls / beyond the floor
    max_range_mm: float = 6000.0

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)


@dataclass(frozen=True)
class Photometric:
    """Per-episode photometric state: identity by default (no domain randomisation)."""

    brightness: Any = 0.0
    contrast: Any = 1.0
    gamma: Any = 1.0
    vignetting: Any = 0.0
    blur: Any = 0.0  # 0..1 blend towards a 3x3 Gaussian blur
    noise_std: Any = 0.0


class CameraModel:
    """Static per-pixel quantities (rays, mip levels) for one camera and one floor texture."""

    def __init__(self, spec: CameraSpec, texture: FloorTexture):
        self.spec = spec
        self.texture = texture
        w, h, f = spec.width, spec.height, spec.focal_px
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        self.ray_a = ((u - w / 2) / f).reshape(-1).astype(np.float32)  # right
        self.ray_b = ((v - h / 2) / f).reshape(-1).astype(np.float32)  # down
        r2 = ((u - w / 2) ** 2 + (v - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        self.radius_sq = r2.reshape(-1).astype(np.float32)
        self.tex_data, offsets, sizes = texture.flat()
        lod = self._level_of_detail()
        n_levels = len(texture.levels)
        l0 = np.clip(np.floor(lod), 0, n_levels - 1).astype(np.int32)
        l1 = np.clip(l0 + 1, 0, n_levels - 1).astype(np.int32)
        self.level_blend = np.clip(lod - l0, 0.0, 1.0).astype(np.float32)
        self.level_index = (l0, l1)  # per pixel: the two mip levels blended (the same for every texture of this texel and depth)
        self.levels = []
        for lv in (l0, l1):
            self.levels.append(
                dict(
                    offset=offsets[lv].astype(np.int32),
                    rows=sizes[lv, 0].astype(np.int32),
                    cols=sizes[lv, 1].astype(np.int32),
                    scale=(1.0 / (texture.texel * 2.0**lv)).astype(np.float32),
                )
            )

    def _level_of_detail(self) -> np.ndarray:
        """log2 of a pixel's floor footprint in texels, from finite differences of the nominal camera."""
        spec = self.spec
        gx, gy, hit = ground_points(np, self.ray_a, self.ray_b, 0.0, 0.0, 0.0, spec.mount_height_mm, math.radians(spec.pitch_deg), spec)
        gx = gx.reshape(spec.height, spec.width)
        gy = gy.reshape(spec.height, spec.width)
        du = np.hypot(np.gradient(gx, axis=1), np.gradient(gy, axis=1))
        dv = np.hypot(np.gradient(gx, axis=0), np.gradient(gy, axis=0))
        footprint = np.maximum(np.maximum(du, dv), 1e-3)
        lod = np.log2(footprint / self.texture.texel)
        lod = np.where(hit.reshape(spec.height, spec.width), lod, len(self.texture.levels) - 1)
        return np.clip(lod, 0.0, len(self.texture.levels) - 1).reshape(-1)

    def constants(self, xp) -> dict:
        """The static arrays in namespace `xp` (device arrays under JAX)."""
        c = dict(
            tex=xp.asarray(self.tex_data),
            ray_a=xp.asarray(self.ray_a),
            ray_b=xp.asarray(self.ray_b),
            radius_sq=xp.asarray(self.radius_sq),
            blend=xp.asarray(self.level_blend),
        )
        for k, lv in enumerate(self.levels):
            for name, arr in lv.items():
                c[f"{name}{k}"] = xp.asarray(arr)
        return c


def ground_points(xp, ray_a, ray_b, x, y, yaw, cam_height, pitch, spec: CameraSpec):
    """World floor points (mm) hit by the pixel rays of a robot at (x, y, yaw rad); and a hit mask.

    Shapes broadcast: rays [P], pose and camera terms [B, 1] give [B, P].
    """
    cp, sp = xp.cos(pitch), xp.sin(pitch)
    # camera axes in the robot frame (x forward, y left, z up), pitched down by `pitch`
    dx = cp - ray_b * sp
    dy = -ray_a
    dz = -sp - ray_b * cp
    hit = dz < -1e-4
    t = cam_height / xp.where(hit, -dz, 1.0)
    t = xp.minimum(t, spec.max_range_mm)
    fx = spec.mount_forward_mm + t * dx
    fy = t * dy
    cy, sy = xp.cos(yaw), xp.sin(yaw)
    return x + cy * fx - sy * fy, y + sy * fx + cy * fy, hit


def _sample_level(xp, tex, gx, gy, origin, offset, rows, cols, scale):
    """Bilinear sample of one mip level at floor points (mm); clamped at the texture's border."""
    u = (gx - origin[0]) * scale - 0.5
    v = (gy - origin[1]) * scale - 0.5
    j = xp.clip(xp.floor(u), 0, cols - 2)
    i = xp.clip(xp.floor(v), 0, rows - 2)
    fu = xp.clip(u - j, 0.0, 1.0)
    fv = xp.clip(v - i, 0.0, 1.0)
    base = offset + i.astype(xp.int32) * cols + j.astype(xp.int32)
    t00, t01 = tex[base], tex[base + 1]
    t10, t11 = tex[base + cols], tex[base + cols + 1]
    top = t00 + (t01 - t00) * fu
    bottom = t10 + (t11 - t10) * fu
    return top + (bottom - top) * fv


def render_floor(xp, consts: dict, model: CameraModel, x, y, yaw, cam_height, pitch, origin=None):
    """Linear floor brightness seen by robots at (x, y, yaw): [B, H*W] in [0, 1].

    `origin` (x, y) of the texture, each a scalar or [B, 1] (robots on different courses' textures,
    `world.CourseStack`); default: the model's texture's.
    """
    spec = model.spec
    gx, gy, hit = ground_points(xp, consts["ray_a"], consts["ray_b"], x, y, yaw, cam_height, pitch, spec)
    origin = model.texture.origin if origin is None else origin
    s0 = _sample_level(xp, consts["tex"], gx, gy, origin, consts["offset0"], consts["rows0"], consts["cols0"], consts["scale0"])
    s1 = _sample_level(xp, consts["tex"], gx, gy, origin, consts["offset1"], consts["rows1"], consts["cols1"], consts["scale1"])
    floor = s0 + (s1 - s0) * consts["blend"]
    return xp.where(hit, floor, spec.background)


def hash_uniform(xp, index, seed):
    """Uniform [0, 1) numbers from an integer hash (cheap, identical in numpy and JAX)."""
    h = (index.astype(xp.uint32) * xp.uint32(0x9E3779B1)) ^ seed.astype(xp.uint32)
    h = h ^ (h >> xp.uint32(16))
    h = h * xp.uint32(0x85EBCA6B)
    h = h ^ (h >> xp.uint32(13))
    h = h * xp.uint32(0xC2B2AE35)
    h = h ^ (h >> xp.uint32(16))
    return (h >> xp.uint32(8)).astype(xp.float32) * (1.0 / 16777216.0)


def blur3(xp, img, height: int, width: int):
    """3x3 binomial blur of [B, H*W] images (edge pixels replicate)."""
    b = img.reshape(img.shape[:-1] + (height, width))
    pad = xp.concatenate([b[..., :1, :], b, b[..., -1:, :]], axis=-2)
    b = 0.25 * pad[..., :-2, :] + 0.5 * pad[..., 1:-1, :] + 0.25 * pad[..., 2:, :]
    pad = xp.concatenate([b[..., :, :1], b, b[..., :, -1:]], axis=-1)
    b = 0.25 * pad[..., :, :-2] + 0.5 * pad[..., :, 1:-1] + 0.25 * pad[..., :, 2:]
    return b.reshape(img.shape)


def photometric(xp, consts: dict, spec: CameraSpec, img, ph: Photometric, noise_seed):
    """Exposure, gamma, vignetting, blur, sensor noise and 8-bit quantisation of [B, H*W] images.

    Parameters of `ph` are scalars or [B, 1] arrays; `noise_seed` is a [B, 1] uint32 per frame.
    """
    img = xp.clip(img * ph.contrast + ph.brightness, 0.0, 1.0)
    img = img ** ph.gamma
    img = img * (1.0 - ph.vignetting * consts["radius_sq"])
    img = img + (blur3(xp, img, spec.height, spec.width) - img) * ph.blur
    n = spec.height * spec.width
    index = xp.arange(n, dtype=xp.uint32)
    u1 = hash_uniform(xp, index, noise_seed)
    u2 = hash_uniform(xp, index + xp.uint32(n), noise_seed)
    img = img + (u1 + u2 - 1.0) * (math.sqrt(6.0) * ph.noise_std)  # triangular noise of std noise_std
    return xp.round(xp.clip(img, 0.0, 1.0) * 255.0) * (1.0 / 255.0)
