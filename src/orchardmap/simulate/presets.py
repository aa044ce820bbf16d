"""Simulation configuration, the named presets (``small``, ``paper``, ``bumpy``, ``slope``) and
the training systems (``CROWNS``: ``--crown`` on any preset, and a preset of each name)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from orchardmap.errors import ConfigError
from orchardmap.simulate.gnss import GnssParams
from orchardmap.simulate.lidar import LidarParams
from orchardmap.simulate.orchard import OrchardParams
from orchardmap.simulate.vehicle import Mount, VehicleParams

#: 2022-09-15 03:00:00 UTC (11:00 in Beijing), BBCH 91 for pears near Pinggu.
DEFAULT_START_TIME_S = 1663210800.0


@dataclass
class SimConfig:
    """Everything one simulated drive depends on (with the seed, it fixes every output byte)."""

    preset: str = "paper"
    seed: int = 0
    lat_deg: float = 40.18
    lon_deg: float = 116.97
    #: Ellipsoidal height of the origin (ground at the base of tree 0 of row 0), metres.
    h_m: float = 23.0
    row_angle_deg: float = 12.75
    start_time_s: float = DEFAULT_START_TIME_S
    orchard: OrchardParams = field(default_factory=OrchardParams)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    mount: Mount = field(default_factory=Mount)
    lidar: LidarParams = field(default_factory=LidarParams)
    gnss: GnssParams = field(default_factory=GnssParams)
    #: Field-crew measurement noise for trees.csv.
    crew_position_sigma_m: float = 0.02
    crew_height_sigma_m: float = 0.05
    #: Packets simulated per work unit (fixes the random streams, so results do not depend on
    #: the number of worker processes).
    chunk_packets: int = 200

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["orchard"] = self.orchard.to_dict()
        return out


def _small() -> SimConfig:
    cfg = SimConfig(preset="small")
    cfg.orchard = OrchardParams(rows=3, trees_per_row=4)
    cfg.vehicle = VehicleParams(alleys=(0, 1), headland_m=0.8, standstill_start_s=0.6,
                                standstill_end_s=0.3, turn_speed_m_s=1.0, accel_m_s2=0.6,
                                decel_m_s2=0.8)
    return cfg


def _paper() -> SimConfig:
    return SimConfig(preset="paper")


def _bumpy() -> SimConfig:
    cfg = SimConfig(preset="bumpy")
    cfg.orchard = OrchardParams(bump_waves=6, bump_amplitude_m=0.06,
                                bump_wavelength_m=(1.0, 3.0))
    cfg.gnss = GnssParams(heading_sentence="hdt")
    return cfg


def _slope() -> SimConfig:
    cfg = SimConfig(preset="slope")
    cfg.orchard = OrchardParams(slope_x=0.08, slope_y=0.04, ground_amplitude_m=0.06)
    cfg.gnss = GnssParams(heading_sentence="tra")
    return cfg


#: Training systems: the orchard parameters that make each (spacing, heights, crown), applied
#: on top of any preset by :func:`apply_crown`. ``pear`` is the paper's high spindle (the
#: defaults).
CROWNS: dict[str, dict] = {
    "pear": {},
    # Apple tall spindle: narrow crowns 1 m apart.
    "apple": dict(row_spacing_m=3.5, plant_spacing_m=1.0, height_mean_m=3.3,
                  height_sigma_m=0.25, height_min_m=2.8, height_max_m=3.9,
                  crown_base_m=(0.5, 0.7), crown_radius_m=(0.3, 0.4), trunk_radius_m=(0.03, 0.05),
                  branch_probability=0.4),
    # V-trellis (Tatura): two leaders per tree leaning ~25 deg into the alleys.
    "v-trellis": dict(training="v_trellis", row_spacing_m=5.0, plant_spacing_m=1.0,
                      height_mean_m=3.3, height_sigma_m=0.25, height_min_m=2.8,
                      height_max_m=3.9, crown_base_m=(0.4, 0.6), trunk_radius_m=(0.04, 0.06),
                      branch_probability=0.0),
    # Open-vase peach: scaffolds around a hollow centre, the apex 1-2 m off the trunk.
    "vase": dict(training="open_vase", row_spacing_m=6.5, plant_spacing_m=5.0,
                 height_mean_m=3.0, height_sigma_m=0.25, height_min_m=2.5, height_max_m=3.6,
                 crown_base_m=(0.5, 0.7), trunk_radius_m=(0.08, 0.12), branch_probability=0.0,
                 scaffold_lean_deg=(38.0, 45.0), scaffold_radius_m=(0.3, 0.45)),
    # Citrus: round, dense crowns from low down.
    "citrus": dict(row_spacing_m=6.0, plant_spacing_m=3.5, height_mean_m=3.4,
                   height_sigma_m=0.3, height_min_m=2.8, height_max_m=4.2, crown_base_m=(0.3, 0.5),
                   crown_radius_m=(1.2, 1.45), crown_along_row_factor=1.0,
                   crown_widest_frac=0.5, extinction_per_m=(3.0, 4.5),
                   trunk_radius_m=(0.08, 0.12), branch_probability=0.0),
    # Hedgerow: crowns that touch along the row (a continuous wall; trees by their trunks).
    "hedgerow": dict(row_spacing_m=4.0, plant_spacing_m=0.9, height_mean_m=3.2,
                     height_sigma_m=0.15, height_min_m=2.8, height_max_m=3.6,
                     crown_base_m=(0.5, 0.7), crown_radius_m=(0.45, 0.55),
                     crown_along_row_factor=1.3, trunk_radius_m=(0.04, 0.06),
                     branch_probability=0.3),
    # Vineyard: a 1.8 m hedge on a trellis, posts every 5 vines and at the row ends.
    "vineyard": dict(row_spacing_m=2.5, plant_spacing_m=1.2, height_mean_m=1.8,
                     height_sigma_m=0.06, height_min_m=1.65, height_max_m=1.95,
                     crown_base_m=(0.8, 0.95), crown_radius_m=(0.18, 0.25),
                     crown_along_row_factor=3.5, crown_widest_frac=0.5,
                     extinction_per_m=(3.0, 5.0), trunk_radius_m=(0.03, 0.05),
                     branch_probability=0.0, post_every=5),
}

#: Length of the rows of a training system's own preset, metres.
CROWN_ROW_LENGTH_M = 24.0


def apply_crown(cfg: SimConfig, name: str) -> SimConfig:
    """Give ``cfg``'s orchard the training system ``name`` (spacing, heights, crown); rows and
    trees per row stay. Returns ``cfg``."""
    if name not in CROWNS:
        raise ConfigError(f"unknown crown {name!r}; choose one of {', '.join(CROWNS)}")
    keep = {"rows": cfg.orchard.rows, "trees_per_row": cfg.orchard.trees_per_row}
    fields = {f.name: getattr(cfg.orchard, f.name) for f in dataclasses.fields(cfg.orchard)}
    defaults = dataclasses.asdict(OrchardParams())
    # Ground, weeds and the like stay as the preset has them; the crown's fields replace.
    fields.update({k: defaults[k] for k in _CROWN_KEYS})
    fields.update(CROWNS[name])
    fields.update(keep)
    cfg.orchard = OrchardParams(**fields)
    return cfg


#: Every OrchardParams field a training system may set (reset to the pear's before applying).
_CROWN_KEYS = sorted({k for v in CROWNS.values() for k in v} | {"training"})


def trees_for_length(cfg: SimConfig, length_m: float) -> int:
    """Trees per row for rows about ``length_m`` long at ``cfg``'s plant spacing (at least 3)."""
    return max(3, int(round(length_m / cfg.orchard.plant_spacing_m)) + 1)


def _crown_preset(name: str):
    def make() -> SimConfig:
        cfg = SimConfig(preset=name)
        apply_crown(cfg, name)
        cfg.orchard.rows = 3
        cfg.orchard.trees_per_row = trees_for_length(cfg, CROWN_ROW_LENGTH_M)
        return cfg
    return make


PRESETS = {"small": _small, "paper": _paper, "bumpy": _bumpy, "slope": _slope,
           **{name: _crown_preset(name) for name in CROWNS}}


def _demo() -> SimConfig:
    # What `orchardmap demo` drives: rows long enough that the field sheet fixes the row
    # bearing to a few hundredths of a degree (one row's fitted bearing scatters as
    # trees^-1.5: 0.05 deg for 24 trees with 4 cm planting and 2 cm crew noise, 0.8 deg for
    # the small preset's 4), both alleys between the three rows, short headlands: ~85 s.
    cfg = SimConfig(preset="demo")
    cfg.orchard = OrchardParams(rows=3, trees_per_row=24)
    cfg.vehicle = VehicleParams(alleys=(0, 1), headland_m=0.8, standstill_start_s=0.6,
                                standstill_end_s=0.3, turn_speed_m_s=1.0, accel_m_s2=0.6,
                                decel_m_s2=0.8)
    return cfg


PRESETS["demo"] = _demo


def preset(name: str, *, seed: int | None = None, rows: int | None = None,
           length_m: float | None = None) -> SimConfig:
    """A fresh configuration for a named preset; ``seed``, ``rows`` and rows about
    ``length_m`` metres long (trees per row from :func:`trees_for_length`) replace the
    preset's where given.

    >>> preset("small").orchard.rows
    3
    >>> c = preset("citrus", seed=7, rows=4, length_m=40.0)
    >>> c.seed, c.orchard.rows, c.orchard.trees_per_row
    (7, 4, 12)
    """
    try:
        cfg = PRESETS[name]()
    except KeyError:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
    if seed is not None:
        cfg.seed = seed
    if rows is not None:
        cfg.orchard.rows = rows
    if length_m is not None:
        cfg.orchard.trees_per_row = trees_for_length(cfg, length_m)
    return cfg
