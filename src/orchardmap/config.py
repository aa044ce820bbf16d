"""Build configuration: one pydantic model per pipeline stage.

Precedence: the defaults here < a TOML or YAML file (``--config FILE``) < command-line flags.
The resolved configuration is saved with every output (``BuildConfig.model_dump(mode="json")``).

A file holds one table per stage, e.g. (TOML)::

    [range_filter]
    max_m = 15.0

    [mount]
    roll_deg = -45.0
    lever_arm_m = [0.0, 0.8, -0.5]

    [row_angle]
    row_angle_deg = 12.75
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orchardmap.errors import ConfigError

__all__ = [
    "DecodeConfig",
    "RangeFilterConfig",
    "GroundConfig",
    "MountConfig",
    "GeorefConfig",
    "AttitudeConfig",
    "RowAngleConfig",
    "SteadyConfig",
    "VoxelConfig",
    "OriginConfig",
    "BuildConfig",
    "load_config",
    "merge_overrides",
]


class _Stage(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DecodeConfig(_Stage):
    """LiDAR decoding and clocks."""

    sensor: Literal["auto", "rs16", "helios16p", "vlp16"] = "auto"
    time_source: Literal["auto", "lidar", "host"] = Field(
        "auto",
        description="LiDAR point times: the packet header clock, the host capture clock, or "
        "auto (the packet clock unless it is far from the GNSS clock and host time is known)",
    )
    lidar_time_offset_s: float = Field(
        0.0, description="Added to every LiDAR time (a known LiDAR-to-GNSS clock offset)"
    )
    max_clock_offset_s: float = Field(
        0.5, gt=0, description="LiDAR/GNSS clock difference above which it is reported"
    )
    calibration_csv: str | None = Field(
        None,
        description="RoboSense angle file (one vert_deg,horiz_deg line per laser, as nebula and "
        "rs_driver read it); replaces the DIFOP's angles",
    )


class RangeFilterConfig(_Stage):
    """Points kept by their measured range (paper: 0.2–20 m)."""

    min_m: float = Field(0.2, ge=0)
    max_m: float = Field(20.0, gt=0)

    @model_validator(mode="after")
    def _order(self) -> RangeFilterConfig:
        if self.max_m <= self.min_m:
            raise ValueError(f"max_m ({self.max_m}) must exceed min_m ({self.min_m})")
        return self


class GroundConfig(_Stage):
    """Per-frame ground split; passed to :class:`orchardmap.ground.GroundTracker`."""

    method: Literal["constrained", "paper"] = Field(
        "constrained", description="'constrained' (ours) or 'paper' (RANSAC as printed)"
    )
    distance_threshold_m: float = Field(0.2, gt=0, description="Inlier distance (paper 0.2 m)")
    ransac_n: int | None = Field(None, ge=3, description="Points per sample (paper 50)")
    max_iterations: int | None = Field(None, ge=1, description="RANSAC iterations (paper 10,000)")
    max_normal_angle_deg: float = Field(
        10.0, gt=0, description="Plane normal within this of the normal expected from the mount"
    )
    local_cell_m: float | None = Field(None, gt=0, description="Local ground pass cell size")
    min_inlier_fraction: float = Field(0.05, ge=0, le=1)
    seed: int = 0
    options: dict[str, Any] = Field(
        default_factory=dict, description="Further keyword arguments for segment_ground"
    )

    def tracker_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :class:`orchardmap.ground.GroundTracker`."""
        kw: dict[str, Any] = {
            "method": self.method,
            "distance_threshold_m": self.distance_threshold_m,
            "max_normal_angle_deg": self.max_normal_angle_deg,
            "seed": self.seed,
            "min_inlier_fraction": self.min_inlier_fraction,
        }
        for k in ("ransac_n", "max_iterations", "local_cell_m"):
            v = getattr(self, k)
            if v is not None:
                kw[k] = v
        kw.update(self.options)
        return kw


class MountConfig(_Stage):
    """LiDAR → vehicle extrinsic and the antenna baseline (docs/architecture.md)."""

    roll_deg: float = -45.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    lever_arm_m: tuple[float, float, float] = (0.0, 0.8, -0.5)
    heading_offset_deg: float = Field(
        0.0, description="Receiver heading minus vehicle heading (antenna baseline on the body)"
    )


class OriginConfig(_Stage):
    """A fixed ENU origin (WGS-84 degrees, ellipsoidal metres)."""

    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    h: float = 0.0


class GeorefConfig(_Stage):
    """Pose from the GNSS track."""

    fix_qualities: list[int] = Field(
        default_factory=lambda: [4],
        description="GGA fix qualities accepted (4 = RTK fixed; add 5 for RTK float)",
    )
    max_gap_s: float = Field(
        0.5, gt=0, description="Longest interval between usable epochs that is interpolated"
    )
    origin: OriginConfig | None = Field(
        None, description="ENU origin; default: the first RTK-fixed position, rounded"
    )
    origin_round_deg: float = Field(1e-5, gt=0, description="Rounding of the default origin")
    origin_round_m: float = Field(1.0, gt=0)


class AttitudeConfig(_Stage):
    """Roll and pitch of the vehicle (beyond the paper: its Figs. 12–13)."""

    source: Literal["auto", "ground", "receiver", "none"] = Field(
        "auto",
        description="auto: the receiver's pitch/roll when it sends them, else the ground plane",
    )
    smoothing_frames: int = Field(
        3, ge=1, description="Centred moving-average window over per-frame estimates, frames"
    )
    max_tilt_deg: float = Field(
        15.0, gt=0, description="Per-frame estimates tilted more than this are not trusted"
    )
    terrain_from_track: bool = Field(
        True,
        description="Add the terrain's tilt under the vehicle, from a plane through the RTK "
        "path, to the ground-plane attitude (which only sees the tilt relative to the terrain)",
    )


class RowAngleConfig(_Stage):
    """Row bearing from the heading histogram (paper §2.2.1)."""

    row_angle_deg: float | None = Field(None, description="Given row bearing; skips estimation")
    method: Literal["histogram", "passes"] = Field(
        "histogram",
        description="histogram: axial mean of the headings near the histogram peak (paper, "
        "refined); passes: the common direction of the driven passes (total least squares)",
    )
    bin_deg: float = Field(0.5, gt=0, le=10)
    refine_halfwidth_deg: float = Field(
        3.0, gt=0, description="Samples within this of the peak are averaged (axial mean)"
    )
    min_speed_m_s: float = Field(0.3, ge=0)


class SteadyConfig(_Stage):
    """Steady driving along the rows (paper §2.2.4): turns and speed changes dropped."""

    enabled: bool = True
    speed_band: float = Field(
        0.2, gt=0, description="Kept when |speed − pass speed| ≤ band × pass speed"
    )
    max_heading_dev_deg: float = Field(
        15.0, gt=0, description="Farther than this from the row bearing is a headland turn"
    )
    min_pass_s: float = Field(3.0, ge=0, description="Shorter runs are not passes")
    min_speed_m_s: float = Field(0.2, ge=0)


class VoxelConfig(_Stage):
    """Voxel grid anchored at the origin in the row frame."""

    voxel_m: list[float] = Field(default_factory=lambda: [0.25])
    min_points: int = Field(5, ge=1)
    # rays through voxels (orchardmap.rays): hits, pulses, path per voxel and plant area density
    rays: bool = Field(True, description="Walk every firing's ray through the voxels")
    min_pulses: int = Field(5, ge=1, description="Pulses a voxel needs to be observed")
    pad_max_m2_m3: float = Field(5.0, gt=0, description="Cap of the plant area density")
    leaf_projection_g: float = Field(0.5, gt=0, le=1, description="G of PAD = attenuation / G")
    ray_below_m: float = Field(3.0, gt=0, description="Rays walked to this far below the LiDAR")
    # 3.5 m: every plant voxel of the simulated orchards (trees to 4.5 m, LiDAR 1.5 m up, the
    # slope preset's uphill rows) stays observed, with 0.87x the voxel steps of 5 m
    # (docs/voxel-rays.md); raise it for trees taller than the LiDAR's height + 3.5 m
    ray_above_m: float = Field(3.5, gt=0, description="Rays walked to this far above the LiDAR")
    ray_reach_m: float = Field(10.0, gt=0, description="Rays walked to this horizontal distance")
    ray_voxel_m: list[float] | None = Field(
        None, description="Voxel sizes that get rays (None: every size in voxel_m)")

    @field_validator("voxel_m")
    @classmethod
    def _positive(cls, v: list[float]) -> list[float]:
        if not v or any(not (s > 0) for s in v):
            raise ValueError("voxel sizes must be positive")
        return v


class TerrainConfig(_Stage):
    """The terrain grid of ground returns stored in every map (orchardmap.terrain)."""

    enabled: bool = Field(True, description="Store the ground returns' terrain grid in the map")
    cell_m: float = Field(0.25, gt=0, le=2.0, description="Terrain cell edge, metres")
    bin_m: float = Field(0.05, gt=0, le=0.5, description="Height slice of the cell histograms")
    max_range_m: float = Field(
        20.0, gt=0, description="Ground returns farther from the LiDAR are left out"
    )


class BuildConfig(_Stage):
    """Every stage of ``orchardmap build``."""

    decode: DecodeConfig = Field(default_factory=DecodeConfig)
    range_filter: RangeFilterConfig = Field(default_factory=RangeFilterConfig)
    ground: GroundConfig = Field(default_factory=GroundConfig)
    mount: MountConfig = Field(default_factory=MountConfig)
    georef: GeorefConfig = Field(default_factory=GeorefConfig)
    attitude: AttitudeConfig = Field(default_factory=AttitudeConfig)
    row_angle: RowAngleConfig = Field(default_factory=RowAngleConfig)
    steady: SteadyConfig = Field(default_factory=SteadyConfig)
    voxels: VoxelConfig = Field(default_factory=VoxelConfig)
    terrain: TerrainConfig = Field(default_factory=TerrainConfig)

    def to_json_dict(self) -> dict[str, Any]:
        """The configuration as plain JSON types (saved with every output)."""
        return json.loads(self.model_dump_json())


def read_settings_file(path: Path, what: str = "config file",
                       holds: str = "stages") -> dict[str, Any]:
    """A TOML, YAML or JSON file of settings as a dict; ``what`` names the file and ``holds``
    what its top level is in the errors (``ConfigError``)."""
    text = path.read_text(encoding="utf-8")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(f"{what} {path}: use .toml, .yaml/.yml or .json")
    except ConfigError:
        raise
    except Exception as exc:  # the parsers raise their own types
        raise ConfigError(f"{what} {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {path}: expected a table of {holds}")
    return data


def _read_file(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    return read_settings_file(p)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict) and k != "options":
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def merge_overrides(cfg: BuildConfig, overrides: dict[str, Any]) -> BuildConfig:
    """A new config with nested overrides (``{"voxels": {"min_points": 3}}``) applied."""
    return _validate(_deep_merge(cfg.model_dump(), overrides))


def _validate(data: dict[str, Any]) -> BuildConfig:
    try:
        return BuildConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_message(exc)) from exc


def _message(exc: ValidationError) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e["loc"])
        parts.append(f"{loc}: {e['msg']}")
    return "invalid configuration: " + "; ".join(parts)


def load_config(
    path: str | Path | None = None, overrides: dict[str, Any] | None = None
) -> BuildConfig:
    """Defaults < file < overrides.

    Parameters
    ----------
    path : path, optional
        A ``.toml``, ``.yaml``/``.yml`` or ``.json`` file with one table per stage.
    overrides : dict, optional
        Nested values from the command line; ``None`` values are ignored.

    Raises
    ------
    ConfigError
        Unreadable file, unknown key or invalid value (the message names the key).
    """
    data: dict[str, Any] = {}
    if path is not None:
        data = _read_file(path)
    if overrides:
        data = _deep_merge(data, _drop_none(overrides))
    return _validate(data)


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            v = _drop_none(v)
            if v:
                out[k] = v
        elif v is not None:
            out[k] = v
    return out
