"""One track made ready to simulate: floor texture, camera, stacked lane boxes, spawns, and the
per-episode domain-randomisation draw. Shared by the JAX env (training) and `LaneSim` (robot side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel, CameraSpec, Photometric, photometric, render_floor
from .kinematics import MotorModel
from .raster import rasterize
from .rules import LaneGeometry
from .track import Track

# Seed 004's robot settings: what training drives with, and what a deployed model that lacks
# the metadata is assumed to have been trained with.
FORWARD_SPEED_MM_S = 150.0
CONTROL_PERIOD_MS = 100.0
STEERING_LIMIT_DEG = 90.0


@dataclass(frozen=True)
class DomainRandomization:
    """Ranges drawn once per episode; all zero = off. Symmetric ranges are +/- the value."""

    brightness: float = 0.0  # additive, +/-
    contrast: float = 0.0  # multiplicative 1 +/- this
    gamma: float = 0.0  # exponent 1 +/- this
    noise_std: float = 0.0  # sensor noise std drawn in [0, this]
    blur: float = 0.0  # blur blend drawn in [0, this]
    vignetting: float = 0.0  # corner darkening drawn in [0, this]
    camera_height_mm: float = 0.0  # +/-
    camera_pitch_deg: float = 0.0  # +/-
    wheel_radius: float = 0.0  # per-wheel relative error, +/-
    motor_gain: float = 0.0  # per-wheel relative gain error, +/-
    motor_deadband_mm_s: float = 0.0  # drawn in [0, this]
    floor_friction: tuple[float, float] = (1.0, 1.0)  # MJX backend only: sliding friction range
    max_latency_steps: int = 0  # control latency drawn in {0, ..., this} steps

    NUM_DRAWS = 15  # uniforms consumed by `episode_params`


def full_randomization() -> DomainRandomization:
    """The defaults of the full config: what the seed's robot met and its simulator lacked."""
    return DomainRandomization(
        brightness=0.15, contrast=0.25, gamma=0.3, noise_std=0.04, blur=0.8, vignetting=0.35,
        camera_height_mm=15.0, camera_pitch_deg=4.0, wheel_radius=0.05, motor_gain=0.1,
        motor_deadband_mm_s=15.0, floor_friction=(0.6, 1.2), max_latency_steps=2,
    )


def episode_params(xp, u, dr: DomainRandomization, spec: CameraSpec) -> dict:
    """Map uniforms u[..., NUM_DRAWS] in [0, 1) to one episode's physical and photometric params."""
    sym = lambda k, r: (2.0 * u[..., k] - 1.0) * r  # noqa: E731
    pos = lambda k, r: u[..., k] * r  # noqa: E731
    return dict(
        brightness=sym(0, dr.brightness),
        contrast=1.0 + sym(1, dr.contrast),
        gamma=1.0 + sym(2, dr.gamma),
        noise_std=pos(3, dr.noise_std),
        blur=pos(4, dr.blur),
        vignetting=pos(5, dr.vignetting),
        cam_height=spec.mount_height_mm + sym(6, dr.camera_height_mm),
        cam_pitch=(spec.pitch_deg + sym(7, dr.camera_pitch_deg)) * (math.pi / 180.0),
        wheel_scale_left=1.0 + sym(8, dr.wheel_radius),
        wheel_scale_right=1.0 + sym(9, dr.wheel_radius),
        gain_left=1.0 + sym(10, dr.motor_gain),
        gain_right=1.0 + sym(11, dr.motor_gain),
        deadband=pos(12, dr.motor_deadband_mm_s),
        friction=dr.floor_friction[0] + u[..., 13] * (dr.floor_friction[1] - dr.floor_friction[0]),
        latency=xp.minimum(xp.floor(u[..., 14] * (dr.max_latency_steps + 1)), dr.max_latency_steps).astype(xp.int32),
    )


def motor_model(params: dict) -> MotorModel:
    return MotorModel(params["gain_left"], params["gain_right"], params["wheel_scale_left"], params["wheel_scale_right"], params["deadband"])


def photometric_params(params: dict, expand) -> Photometric:
    return Photometric(*(expand(params[k]) for k in ("brightness", "contrast", "gamma", "vignetting", "blur", "noise_std")))


@dataclass
class LaneWorld:
    track: Track
    camera: CameraModel
    geometry: LaneGeometry  # stacked over lanes
    spawns: np.ndarray  # [S, 5]: x, y, phi_deg, box_id, lane index
    lane_names: list[str] = field(default_factory=list)

    @classmethod
    def from_track(cls, track: Track | str | Path, spec: CameraSpec | None = None, texel_mm: float = 5.0) -> "LaneWorld":
        if not isinstance(track, Track):
            track = Track.load(track)
        spec = spec or CameraSpec()
        camera = CameraModel(spec, rasterize(track, texel=texel_mm))
        names = track.lane_names
        geometry = LaneGeometry.stack([track.boxes(n) for n in names])
        spawns = np.array([[s.x, s.y, s.phi_deg, s.box_id, names.index(s.lane)] for s in track.spawns], dtype=np.float64)
        if len(spawns) == 0:
            raise ValueError(f"track {track.name!r} has no spawns; every track needs a spawn catalogue")
        return cls(track, camera, geometry, spawns, names)

    def observe(self, xp, consts: dict, x, y, yaw_rad, params: dict, noise_seed):
        """Camera frames [B, 1, H, W] float32 in [0, 1] of robots at (x, y, yaw), one per row."""
        return camera_frames(xp, consts, self.camera, x, y, yaw_rad, params, noise_seed)


def camera_frames(xp, consts: dict, camera: CameraModel, x, y, yaw_rad, params: dict, noise_seed, origin=None):
    """Frames [B, 1, H, W] of robots at (x, y, yaw): floor render, then the photometric model."""
    spec = camera.spec
    col = lambda a: xp.asarray(a)[..., None]  # noqa: E731
    floor = render_floor(xp, consts, camera, col(x), col(y), col(yaw_rad), col(params["cam_height"]), col(params["cam_pitch"]), origin)
    img = photometric(xp, consts, spec, floor, photometric_params(params, col), col(noise_seed))
    return img.reshape(img.shape[:-1] + (1, spec.height, spec.width)).astype(xp.float32)


PER_COURSE_LEVEL_KEYS = tuple(f"{name}{k}" for k in (0, 1) for name in ("offset", "rows", "cols"))


@dataclass
class CourseStack:
    """Several tracks in one set of arrays, so that one program drives robots on any of them.

    Textures are concatenated into one flat array; per course and pixel, the offsets and sizes of
    the two mip levels the pixel blends (`CameraModel.level_index`, the same for every texture of
    one texel size and depth). Boxes of every (course, lane) are stacked with `LaneGeometry.stack`
    (course c's lane l is row c * L + l, lanes padded with FAR_BOX); spawn catalogues are padded
    to the longest (rows past a course's count repeat its first spawn, never drawn).
    """

    worlds: list[LaneWorld]
    geometry: LaneGeometry  # [C * L, N_max, ...]
    spawns: np.ndarray  # [C, S_max, 5]
    num_spawns: np.ndarray  # [C] int32
    lane_names: list[str]

    @classmethod
    def from_worlds(cls, worlds: list[LaneWorld]) -> "CourseStack":
        first = worlds[0]
        for w in worlds[1:]:
            if w.lane_names != first.lane_names:
                raise ValueError(f"courses {first.track.name!r} and {w.track.name!r} have different lanes "
                                 f"({first.lane_names} vs {w.lane_names}); every course of a set needs the same lane names")
            if (w.camera.texture.texel, len(w.camera.texture.levels)) != (first.camera.texture.texel, len(first.camera.texture.levels)):
                raise ValueError("every course of a set must be rasterised at one texel size and mip depth")
        geometry = LaneGeometry.stack([w.track.boxes(n) for w in worlds for n in w.lane_names])
        s_max = max(len(w.spawns) for w in worlds)
        spawns = np.stack([np.concatenate([w.spawns, np.repeat(w.spawns[:1], s_max - len(w.spawns), 0)]) for w in worlds])
        return cls(worlds, geometry, spawns, np.array([len(w.spawns) for w in worlds], np.int32), list(first.lane_names))

    @property
    def camera(self) -> CameraModel:
        return self.worlds[0].camera  # rays, pixel mip levels, blend: shared by every course

    def geometry_row(self, course, lane):
        return course * len(self.lane_names) + lane

    def constants(self, xp) -> dict:
        """`CameraModel.constants` for every course: `tex` all textures; offset/rows/cols{k} [C, P]; origin [C, 2]."""
        consts = {k: v for k, v in self.camera.constants(np).items() if k not in PER_COURSE_LEVEL_KEYS and k != "tex"}
        sizes = [len(w.camera.tex_data) for w in self.worlds]
        if sum(sizes) >= 2**31:
            raise ValueError(f"{len(self.worlds)} course textures hold {sum(sizes):,} texels, more than int32 offsets reach; "
                             "use fewer courses or a coarser env.texel_mm")
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        consts["tex"] = np.concatenate([w.camera.tex_data for w in self.worlds])
        level_sizes = [np.array([lv.shape for lv in w.camera.texture.levels], np.int64) for w in self.worlds]  # [L, 2] each
        level_starts = [np.concatenate([[0], np.cumsum(sz[:, 0] * sz[:, 1])[:-1]]) for sz in level_sizes]  # as FloorTexture.flat
        for k, level in enumerate(self.camera.level_index):
            consts[f"offset{k}"] = np.stack([start + ls[level] for start, ls in zip(starts, level_starts)]).astype(np.int32)
            consts[f"rows{k}"] = np.stack([sz[level, 0] for sz in level_sizes]).astype(np.int32)
            consts[f"cols{k}"] = np.stack([sz[level, 1] for sz in level_sizes]).astype(np.int32)
        consts["origin"] = np.array([w.camera.texture.origin for w in self.worlds], np.float32)
        return {k: xp.asarray(v) for k, v in consts.items()}

    def observe(self, xp, consts: dict, course, x, y, yaw_rad, params: dict, noise_seed):
        """Camera frames [B, 1, H, W] of robots at (x, y, yaw) on courses `course` [B]."""
        course = xp.asarray(course)
        own = {**consts, **{k: consts[k][course] for k in PER_COURSE_LEVEL_KEYS}}
        origin = consts["origin"][course]
        return camera_frames(xp, own, self.camera, x, y, yaw_rad, params, noise_seed, (origin[:, 0:1], origin[:, 1:2]))

    def device_bytes(self) -> int:
        """Bytes of the stacked arrays a device holds (textures, level tables, boxes, spawns)."""
        geo = sum(np.asarray(a).nbytes for a in (self.geometry.corners, self.geometry.centroids, self.geometry.intersection))
        return int(sum(w.camera.tex_data.nbytes for w in self.worlds) + geo + self.spawns.astype(np.float32).nbytes
                   + 6 * len(self.worlds) * self.camera.ray_a.size * 4)


def steer_command(xp, action, limit_deg, quantize: bool = True):
    """RoBIOS angular command from the policy's tanh(u) in [-1, 1]: int(clip(limit * tanh u))."""
    cmd = xp.clip(action * limit_deg, -limit_deg, limit_deg)
    return xp.trunc(cmd) if quantize else cmd
