"""The sprayer file: nozzles, valves, lever arm, latency and speed, validated (TOML/YAML/JSON).

A file (TOML)::

    name = "low sprayer, 6 nozzles a side"
    planned_speed_m_s = 1.2        # driving speed the plan is made for
    latency_s = 0.15               # valve + compute + link, from command to spray
    lever_arm_m = [0.0, -1.8, 0.0] # main antenna -> nozzle plane (x right, y fwd, z up)
    sides = ["left", "right"]      # the nozzle list is mounted on each side (mirrored)
    pressure_bar = 3.0             # the flows below are at this boom pressure ...
    pressure_max_bar = 10.0        # ... which rises with the speed past the planned one, to this

    [valve]
    kind = "pwm"                   # "on-off" | "pwm"
    duty_pct = [20, 40, 60, 80, 100]
    flow_fraction = [0.30, 0.52, 0.70, 0.86, 1.0]   # of the nozzle's max flow; min not zero

    [[nozzles]]                    # lowest first
    height_m = 0.3                 # above the ground
    band_low_m = 0.15              # the vertical band of canopy it covers, above the ground
    band_high_m = 0.45
    lateral_m = 0.35               # out from the sprayer's centre line
    flow_min_l_min = 0.3           # at the working pressure
    flow_max_l_min = 1.2

Every bad field is reported on its own line naming the field and the value given
(:class:`~orchardmap.errors.ConfigError`). Three examples ship in ``orchardmap/data/sprayers``
(:data:`EXAMPLES`): ``tower-airblast`` (4 m high-spindle trees, on/off valves: the on-off dose),
``tower-pwm`` (the same tower with PWM valves and nozzles sized along it for the volume dose)
and ``low-6`` (6 nozzles a side, 0.3–1.8 m, PWM); ``load_sprayer("low-6")`` reads one by name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orchardmap.config import read_settings_file
from orchardmap.errors import ConfigError

__all__ = ["EXAMPLES", "Nozzle", "Sprayer", "Valve", "load_sprayer"]

EXAMPLES_DIR = Path(__file__).parent / "data" / "sprayers"
EXAMPLES = {"tower-airblast": EXAMPLES_DIR / "tower-airblast.toml",
            "tower-pwm": EXAMPLES_DIR / "tower-pwm.toml",
            "low-6": EXAMPLES_DIR / "low-6.toml"}
"""The shipped sprayer files by name."""

MAX_HEIGHT_M = 10.0


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Nozzle(_Model):
    """One nozzle of a side: its height and band above the ground, offset and flow range."""

    height_m: float = Field(gt=0, le=MAX_HEIGHT_M, description="Height above the ground, m")
    band_low_m: float = Field(ge=0, le=MAX_HEIGHT_M, description="Band bottom above ground, m")
    band_high_m: float = Field(gt=0, le=MAX_HEIGHT_M, description="Band top above ground, m")
    lateral_m: float = Field(0.3, ge=0, le=5.0, description="Out from the centre line, m")
    flow_min_l_min: float = Field(ge=0, le=50, description="Lowest flow at working pressure")
    flow_max_l_min: float = Field(gt=0, le=50, description="Highest flow at working pressure")

    @model_validator(mode="after")
    def _ranges(self) -> Nozzle:
        if self.band_high_m <= self.band_low_m:
            raise ValueError(f"band_high_m ({self.band_high_m}) must be above band_low_m "
                             f"({self.band_low_m})")
        if self.flow_min_l_min > self.flow_max_l_min:
            raise ValueError(f"flow_min_l_min ({self.flow_min_l_min}) is above flow_max_l_min "
                             f"({self.flow_max_l_min})")
        return self


class Valve(_Model):
    """On/off solenoids (a nozzle sprays its max flow or nothing), or PWM with a duty → flow
    curve (fraction of the nozzle's max flow, increasing, its minimum above zero)."""

    kind: Literal["on-off", "pwm"] = "on-off"
    duty_pct: list[float] = Field(default_factory=list)
    flow_fraction: list[float] = Field(default_factory=list)

    @model_validator(mode="after")
    def _curve(self) -> Valve:
        if self.kind == "on-off":
            if self.duty_pct or self.flow_fraction:
                raise ValueError("duty_pct/flow_fraction only apply to kind = 'pwm'")
            return self
        d, f = np.asarray(self.duty_pct, float), np.asarray(self.flow_fraction, float)
        if d.size < 2 or d.size != f.size:
            raise ValueError(f"a PWM valve needs duty_pct and flow_fraction of equal length ≥ 2; "
                             f"got {d.size} and {f.size}")
        if not (np.all(np.diff(d) > 0) and np.all(np.diff(f) > 0)):
            raise ValueError(f"duty_pct {self.duty_pct} and flow_fraction {self.flow_fraction} "
                             f"must both increase")
        if not (0 < d[0] and d[-1] <= 100):
            raise ValueError(f"duty_pct must lie in (0, 100]; got {self.duty_pct}")
        if not (0 < f[0] and f[-1] <= 1.0):
            raise ValueError(f"flow_fraction must lie in (0, 1] (a PWM valve's minimum flow is "
                             f"not zero); got {self.flow_fraction}")
        return self

    def duty_for(self, fraction) -> np.ndarray:
        """Duty (%) that gives each flow ``fraction`` of max (0 where the fraction is 0)."""
        fr = np.asarray(fraction, float)
        if self.kind == "on-off":
            return np.where(fr > 0, 100.0, 0.0)
        duty = np.interp(fr, self.flow_fraction, self.duty_pct)
        return np.where(fr > 0, duty, 0.0)


class Sprayer(_Model):
    """A sprayer: the nozzles of one side (mounted on each side in ``sides``), valves,
    antenna-to-nozzle lever arm, latency, planned speed, and the dose settings."""

    name: str = "sprayer"
    planned_speed_m_s: float = Field(gt=0, le=10)
    latency_s: float = Field(ge=0, le=5, description="valve + compute + link, s")
    lever_arm_m: tuple[float, float, float] = Field(
        description="main antenna -> nozzle plane in the vehicle frame (x right, y forward, "
        "z up), m")
    sides: list[Literal["left", "right"]] = Field(default_factory=lambda: ["left", "right"])
    valve: Valve = Field(default_factory=Valve)
    nozzles: list[Nozzle] = Field(min_length=1, max_length=32)
    dose_l_m3: float = Field(0.094, gt=0, le=10,
                             description="litres per m³ of canopy (tree-row-volume dose)")
    below_min: Literal["off", "min"] = Field(
        "off", description="a flow under the nozzle's minimum: off, or the minimum")
    reference_pad_m2_m3: float | None = Field(
        None, gt=0, description="leaf-area dose: plant area density that gets the full volume "
        "dose (default: the map's 90th percentile)")
    step_m: float | None = Field(
        None, gt=0, le=0.25, description="plan step along the alley, m (default: the map's "
        "voxel, at most 0.25 m: the plan switches where the map can tell canopy from gap)")
    band_margin_m: float | None = Field(
        None, ge=0, le=0.5, description="a nozzle also opens for canopy this close above or "
        "below its band (absorbs ground-height error); default 0 on a map with its terrain "
        "grid, 0.1 m on one without (ground from the RTK path's plane)")
    pressure_bar: float | None = Field(
        None, gt=0, le=50, description="boom pressure at which the nozzles' flow_min/max are "
        "given (the working pressure at the planned speed), bar")
    pressure_max_bar: float | None = Field(
        None, gt=0, le=50, description="highest boom pressure the nozzles and pump allow: "
        "faster than the planned speed the rate controller raises the pressure with the "
        "speed (flow ∝ √pressure) up to this, bar; unset: no rise, the flows stay within "
        "flow_max_l_min")

    @model_validator(mode="after")
    def _pressures(self) -> Sprayer:
        p, pmax = self.pressure_bar, self.pressure_max_bar
        if pmax is not None and p is None:
            raise ValueError("pressure_max_bar needs pressure_bar (the pressure the flows are "
                             "given at)")
        if pmax is not None and pmax < p:
            raise ValueError(f"pressure_max_bar ({pmax}) is below pressure_bar ({p})")
        return self

    @field_validator("lever_arm_m")
    @classmethod
    def _lever(cls, v):
        if not all(np.isfinite(v)) or max(abs(x) for x in v) > 20:
            raise ValueError(f"lever arm components must be finite and within ±20 m; got {v}")
        return v

    @field_validator("sides")
    @classmethod
    def _sides(cls, v):
        if not v or len(set(v)) != len(v):
            raise ValueError(f"sides must name left and/or right once each; got {v}")
        return v

    @property
    def n_nozzles(self) -> int:
        """Nozzles per side."""
        return len(self.nozzles)

    @property
    def n_sections(self) -> int:
        """Nozzles in all (sides × nozzles per side)."""
        return len(self.sides) * len(self.nozzles)

    def column(self, name: str) -> np.ndarray:
        """One nozzle field over the nozzles of a side, float64 (n_nozzles,)."""
        return np.array([getattr(n, name) for n in self.nozzles], np.float64)

    def min_flow_l_min(self) -> np.ndarray:
        """The lowest flow each nozzle can give (L/min): the nozzle's minimum, and for PWM
        at least the valve curve's lowest fraction of its max."""
        lo = self.column("flow_min_l_min")
        if self.valve.kind == "pwm":
            lo = np.maximum(lo, self.valve.flow_fraction[0] * self.column("flow_max_l_min"))
        return lo

    @property
    def flow_scale_max(self) -> float:
        """How far above ``flow_max_l_min`` (and ``flow_min_l_min``) the flows can go when the
        boom pressure rises to ``pressure_max_bar``: √(pressure_max / pressure) (1 without a
        pressure range)."""
        if self.pressure_bar is None or self.pressure_max_bar is None:
            return 1.0
        return float(np.sqrt(self.pressure_max_bar / self.pressure_bar))

    def plan_step_m(self, voxel_m: float) -> float:
        """The plan's step along the alley for a map of ``voxel_m`` voxels (m)."""
        return float(self.step_m) if self.step_m is not None else min(0.25, float(voxel_m))


def _messages(exc: ValidationError) -> list[str]:
    lines = []
    for e in exc.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "(file)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "missing":
            lines.append(f"{loc}: missing")
        elif e["type"] in ("value_error", "assertion_error"):
            lines.append(f"{loc}: {msg}")
        else:
            lines.append(f"{loc}: {msg} (got {e.get('input')!r})")
    return lines


def parse_sprayer(data: dict, source: str = "sprayer") -> Sprayer:
    """Validate a sprayer mapping; :class:`ConfigError` lists every bad field on its own line."""
    try:
        return Sprayer.model_validate(data)
    except ValidationError as exc:
        lines = _messages(exc)
        raise ConfigError(f"{source}: {len(lines)} bad field{'s' if len(lines) > 1 else ''}:\n  "
                          + "\n  ".join(lines)) from None


def load_sprayer(path_or_name) -> Sprayer:
    """Read and validate a sprayer file (TOML/YAML/JSON), or a shipped example by name."""
    name = str(path_or_name)
    path = EXAMPLES.get(name, Path(name))
    if not path.is_file():
        raise ConfigError(f"sprayer file not found: {name} (shipped examples: "
                          f"{', '.join(EXAMPLES)})")
    return parse_sprayer(read_settings_file(path, "sprayer file", "settings"), str(path))
