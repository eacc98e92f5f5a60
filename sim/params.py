"""Every parameter that decides a simulated world, as frozen (hashable) dataclasses grouped by the stage that
reads them: roads (cross-sections), layout (network shape), surface (materials and relief), scene (objects and
traffic) and sensor.

A ``WorldParams`` is a single draw: concrete values, no distributions. The named styles are fixed instances
(``sim.presets``); ``sim.randomise`` draws them for the random families. The generators never read a style name,
only these values, so a preset and a random draw go through the same code.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from sim.network import RoadProfile

LAYOUT_KINDS = ("grid", "suburban", "rural")


@dataclass(frozen=True)
class RoadParams:
    """The road classes of a world; the layout decides which road gets which class."""

    main: RoadProfile  # grid: the border streets; suburban: the collectors; rural: the loop road
    streets: tuple[tuple[float, RoadProfile], ...]  # (weight, class) of the ordinary streets
    dead_end: RoadProfile  # cul-de-sacs (suburban) and farm tracks (rural)
    ring: RoadProfile  # roundabout rings (one-way)
    bulb: RoadProfile | None  # the turning bulb's cross-section; None: that of its dead-end street
    oneway_share: float  # share of the grid's inner street lines that are one-way


@dataclass(frozen=True)
class LayoutParams:
    """The shape of the road network. Fields a layout kind does not use are documented as such."""

    kind: str  # one of LAYOUT_KINDS: which generator of sim.layouts
    block_m: tuple[float, float]  # grid and suburban: range of the spacing between street lines
    jitter_m: float  # grid and suburban: random shift of each crossing (0: a regular lattice)
    bend: float  # sideways pull of a street's midpoint, as a share of its length (curvature)
    stem_bend: float  # rural: the same for the roads crossing the loop
    wobble_m: tuple[float, float]  # rural: amplitude range of the loop's radial waves
    crossing_chance: float  # rural: chance that the crossing road goes right through (X) rather than ending (T)
    prune: float  # grid and suburban: share of streets removed between crossings (X turns into T)
    roundabout_share: float  # grid and suburban: share of inner crossings tried as a roundabout
    roundabout_r_m: tuple[float, float]  # range of the roundabout ring's centreline radius
    cul_de_sac_rate: float  # grid and suburban: cul-de-sacs per crossing of the street lattice
    cul_de_sac_min: int  # at least this many are tried (rural: the count itself)
    y_share: float  # share of cul-de-sacs leaving their street at an acute angle (a Y junction)
    lots: int  # parking lots tried beside long streets


@dataclass(frozen=True)
class Material:
    """A ground material: mean lidar reflectivity, its patch-to-patch spread, height roughness (standard
    deviation of the per-cell height noise, m) and the size of its patches (m)."""

    name: str
    reflectivity: float
    spread: float
    roughness_m: float
    wavelength_m: float


@dataclass(frozen=True)
class SurfaceParams:
    """Ground materials and relief. Each road names its materials; everything off the roads is ``ground``."""

    materials: tuple[Material, ...]  # drawn patches follow this order (part of what the seed decides)
    ground: str  # material of the open terrain
    paint: str  # material of lane markings and bay lines
    hill_m: float  # amplitude of the broad (220 m) undulation shared by roads and terrain
    undulation_m: float  # amplitude of the finer (70 m) undulation
    relief_m: float  # amplitude of the 30 m bumps off the road (ramping in beyond the roadside)
    grade: float  # a constant slope across the whole world (rise over run)
    grade_dir_rad: float  # its downhill-to-uphill direction
    cross_fall: float  # the carriageway's banking: rise per metre from the curb line towards the centre
    # How far before a flat road end (a wide road ending at a narrower crossing one) the centreline samples carry
    # the cut: 0 cuts at the last sample only, which on a diagonal road lets a round cap poke a cell or two past
    # the crossing road. Random families use 1.5 m; the named styles keep 0 so their worlds stay as they were.
    cap_reach_m: float

    def material(self, name: str) -> Material:
        for m in self.materials:
            if m.name == name:
                return m
        raise KeyError(f"no material {name!r} in this world's table")


@dataclass(frozen=True)
class SceneParams:
    """How densely a world is furnished (spacings in metres along a road side) and how busy its traffic is."""

    building_spacing: tuple[float, float]
    building_setback: tuple[float, float]  # from the back of the sidewalk (or verge) to the facade
    building_depth: tuple[float, float]
    building_width: tuple[float, float]
    building_height: tuple[float, float]
    building_chance: float
    tree_spacing: float
    tree_chance: float
    pole_spacing: float
    parked_chance: float  # share of parking-strip and lot bays with a car in
    fence_chance: float  # per road side: a fence or hedge line behind the verge
    bush_per_ha: float  # free-standing bushes and trees on open terrain
    moving_cars: int  # other cars driving about, unless the simulation config says otherwise


@dataclass(frozen=True)
class SensorParams:
    """The lidar on the ego car, unless the simulation config says otherwise (see ``sim.log.resolve_config``)."""

    beams: int
    mount_height_m: float
    range_noise_m: float
    dropout: float
    intensity_gain: float


@dataclass(frozen=True)
class WorldParams:
    family: str  # the preset or random family it came from
    setting: str  # urban, suburban, rural (industrial: the held-out family): what the other draws depend on
    roads: RoadParams
    layout: LayoutParams
    surface: SurfaceParams
    scene: SceneParams
    sensor: SensorParams

    def to_json(self) -> str:
        """Every parameter as one JSON object (tuples become lists), keys sorted: the log's metadata."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))
