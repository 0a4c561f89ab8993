"""The fleet file: one YAML document describes a fleet, validated here.

The schema lives on the agent side because a drone reads the same file as the ground station.
Defaults are written once, in these models. `load(path)` raises `ConfigError` whose lines each
name the YAML path of the problem (``graph.edges[3]: agent 9 is not in agents``). See
docs/config.md for the reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    field_validator,
)

from agents.config_base import PositiveFloat, PositiveInt, Real, Vec2, Vec3, _Strict
from agents.config_live import (
    BusConfig,
    Geofence,
    ResponseConfig,
    RuntimeConfig,
    SecurityConfig,
    VehiclesConfig,
)
from agents.config_mission import AgentLoss, MissionStep

__all__ = ["BusConfig", "ConfigError", "FleetConfig", "Geofence", "Real", "ResponseConfig",
           "RuntimeConfig", "SecurityConfig", "VehiclesConfig", "load", "parse"]

class ConfigError(ValueError):
    """A fleet file that cannot be used; `problems` holds (yaml_path, message) pairs."""

    def __init__(self, problems: list[tuple[str, str]], source: str = "config"):
        self.problems = problems
        self.source = source
        lines = "\n".join(f"  {p}: {m}" if p else f"  {m}" for p, m in problems)
        super().__init__(f"{source}: {len(problems)} problem(s)\n{lines}")


class Datum(_Strict):
    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=180)
    alt_m: float = 0.0


class FleetInfo(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")
    datum: Datum = Datum(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


class AgentConfig(_Strict):
    id: int = Field(ge=0)
    start_enu_m: Vec3
    offset_enu_m: Vec3  # v_i of (21): q_vi = q_i + v_i, so the agent's slot is (consensus − v_i)
    body_radius_m: PositiveFloat = 0.25
    static: bool = False  # hovers where it is and runs no formation law (the seed's Section 5)
    # a mission's reserve: waits on the ground under its start until `gcs join` takes it into
    # the flying formation (docs/missions.md); its neighbours fly without it until then
    reserve: bool = False


def _weighted(edge: Any) -> Any:
    """[a, b] → [a, b, 1.0], so one tuple shape carries every edge (and one error each)."""
    if isinstance(edge, list | tuple) and len(edge) == 2:
        return (*edge, 1.0)
    return edge


Edge = Annotated[tuple[int, int, PositiveFloat], BeforeValidator(_weighted)]


class GraphConfig(_Strict):
    # each edge: [a, b] (weight 1) or [a, b, weight]; undirected
    edges: list[Edge] = Field(min_length=0)


class FiniteLaw(_Strict):
    k: PositiveFloat = 0.5


class PredefinedLaw(_Strict):
    k_f: PositiveFloat = 20.0
    tf_s: PositiveFloat = 4.0


class TrackingLawConfig(_Strict):
    """`law: tracking` (beyond the seed, agents/control/tracking.py): the fleet agrees on the
    consensus point first, then each agent flies the inverse of `vehicles.response` along a
    smooth path to its slot, there at t_f."""

    tf_s: PositiveFloat = 4.0
    k_p: PositiveFloat = 1.0  # local position feedback on the agent's own position, 1/s
    # live: an agent without every anchor this long after t0 (or after it began agreeing) says
    # which are missing; it holds until agreed and planned, and for good if planned after t0
    agree_timeout_s: PositiveFloat = 2.0
    # plan detours that keep the references clear of each other and of the obstacles
    # (agents/control/plan.py); false: straight references, avoidance alone
    plan_detours: bool = True


class Ellipsoid(_Strict):
    a_m: PositiveFloat = 0.5
    b_m: PositiveFloat = 0.5
    c_m: PositiveFloat = 1.0
    security: PositiveFloat = 1.0  # R_a on ρ of (16); active while dᵀEd < 1 + R_a²


class VelocityLimitsConfig(_Strict):
    max_speed_m_s: PositiveFloat | None = None
    max_horizontal_m_s: PositiveFloat | None = None
    max_axis_m_s: tuple[PositiveFloat, PositiveFloat, PositiveFloat] | None = None
    max_up_m_s: PositiveFloat | None = None
    max_down_m_s: PositiveFloat | None = None


class ControlConfig(_Strict):
    law: Literal["finite", "predefined", "tracking"] = "predefined"
    finite: FiniteLaw = FiniteLaw()
    predefined: PredefinedLaw = PredefinedLaw()
    tracking: TrackingLawConfig = TrackingLawConfig()
    lambda_: PositiveFloat = Field(5.0, alias="lambda")
    security_distance_m: PositiveFloat = 0.5  # R of (14), from an obstacle's surface
    agent_ellipsoid: Ellipsoid = Ellipsoid()
    transition_s: PositiveFloat = 0.2  # t_d
    # fade of the command's jump when the attended obstacle changes identity; 0: none (the seed
    # as written: the command jumps). Short, because the fade delays avoiding the new obstacle
    handover_s: Annotated[float, Strict(), Field(ge=0)] = 0.05
    sensing_range_m: PositiveFloat = 3.0
    rate_hz: PositiveFloat = 50.0
    velocity_limits: VelocityLimitsConfig = VelocityLimitsConfig()
    # "seed" (also "paper"): the seed's one obstacle at a time with the transition h(t);
    # "one_sided": the same, letting formation motion that gains separation through;
    # "barrier" (the default): every nearby obstacle and agent at once, with a shared escape
    # (docs/barrier.md)
    avoidance: Literal["seed", "paper", "one_sided", "barrier"] = "barrier"
    # beyond the seed: judge every obstacle where the agent (and the other agent) will be this
    # many seconds ahead at their present velocities, so that a vehicle that lags its command
    # (PX4: ~0.3–0.5 s) starts braking before the security distance, not at it. 0: the seed
    lookahead_s: Annotated[float, Strict(), Field(ge=0, le=5)] = 0.0
    # beyond the seed, law predefined: where a slot around the consensus point of the fleet
    # file's starts lies within R + 0.2 m of an obstacle, the formation's point moves by δ to
    # the nearest place its slots are clear, by t_f, each agent on a planned path and pinned
    # to it (gain k_f/2), so that avoidance, the limits and late periods do not move the point
    # back; where none is blocked but an obstacle is within sensing range of the straight
    # paths, the point is pinned where it is (docs/barrier.md). With no obstacle that near,
    # the seed's law to the bit
    clear_slots: bool = False

    @property
    def tf_s(self) -> float | None:
        """The time set for the formation: the predefined-time or the tracking law's t_f (None
        for the finite-time law, whose time depends on the start)."""
        if self.law == "predefined":
            return self.predefined.tf_s
        return self.tracking.tf_s if self.law == "tracking" else None

    @property
    def scheme(self) -> str:
        """`avoidance` by its one name: "seed" for "paper" (its old name)."""
        return "seed" if self.avoidance == "paper" else self.avoidance

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ColumnObstacle(_Strict):
    type: Literal["column"]
    name: str | None = None
    center_xy_m: Vec2
    radius_m: PositiveFloat
    z_min_m: float = 0.0
    z_max_m: float = 1e6


class SphereObstacle(_Strict):
    type: Literal["sphere"]
    name: str | None = None
    center_enu_m: Vec3
    radius_m: PositiveFloat


class BoxObstacle(_Strict):
    type: Literal["box"]
    name: str | None = None
    min_enu_m: Vec3
    max_enu_m: Vec3


class PrismObstacle(_Strict):
    type: Literal["prism"]
    name: str | None = None
    vertices_xy_m: list[Vec2] = Field(min_length=3)
    z_min_m: float = 0.0
    z_max_m: float = 1e6


Obstacle = Annotated[
    ColumnObstacle | SphereObstacle | BoxObstacle | PrismObstacle, Field(discriminator="type")
]


class StartBox(_Strict):
    min_enu_m: Vec3
    max_enu_m: Vec3


class SimulationConfig(_Strict):
    dt_s: PositiveFloat = 0.001
    duration_s: PositiveFloat = 10.0
    dynamics: Literal["ideal", "first-order", "px4"] = "ideal"
    seed: int = 0
    tolerance_m: PositiveFloat = 0.05
    start_box: StartBox | None = None
    # each random start (`gcs sim --random-start S`, every Monte-Carlo run) also draws its own
    # connected graph of this many edges from S (`gcs.sim.random_graph`); graph.edges is the
    # graph of every other run, and of the live fleet
    random_graph_edges: PositiveInt | None = None

    @field_validator("dt_s")
    @classmethod
    def _dt_small(cls, v: float) -> float:
        if v > 0.1:
            raise ValueError("dt_s above 0.1 s is too coarse to simulate a vehicle")
        return v


class FleetConfig(_Strict):
    version: Literal[1]
    fleet: FleetInfo
    agents: list[AgentConfig] = Field(min_length=1)
    graph: GraphConfig
    control: ControlConfig = ControlConfig()
    obstacles: list[Obstacle] = Field(default_factory=list)
    simulation: SimulationConfig = SimulationConfig()
    vehicles: VehiclesConfig = VehiclesConfig()
    bus: BusConfig = BusConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    security: SecurityConfig = SecurityConfig()
    # what the formation does once formed (agents/config_mission.py); none: one `form`
    mission: list[MissionStep] | None = Field(None, min_length=1)
    # an agent lost in flight (its process gone, FAULT, silent): `land` ends the mission and
    # lands the fleet; `continue` flies the mission on without it (its vehicle landed)
    on_agent_loss: AgentLoss = "land"
    # with `continue`: the ground reassigns the slots of the shapes still to fly among the
    # agents left (a reshape of the current shape without the lost at the next step boundary,
    # and every later shape made for them: agents.mission_amend.reassigned)
    reassign_slots: bool = False

    # ---- derived views --------------------------------------------------------------------
    @property
    def ids(self) -> list[int]:
        return [a.id for a in self.agents]

    def index_of(self, agent_id: int) -> int:
        return self.ids.index(agent_id)

    def edge_indices(self) -> tuple[list[tuple[int, int]], list[float]]:
        pos = {a: i for i, a in enumerate(self.ids)}
        pairs = [(pos[e[0]], pos[e[1]]) for e in self.graph.edges]
        weights = [float(e[2]) for e in self.graph.edges]
        return pairs, weights

    def keys_dir(self) -> Path:
        """The fleet's key directory (`SecurityConfig`; `load` has made a relative one
        absolute, from the file's directory)."""
        from agents.keys import default_keys_dir

        d = self.security.keys_dir
        return Path(d).expanduser() if d else default_keys_dir(self.fleet.name)

    def signs_mavlink(self, link: str | None = None) -> bool:
        """Whether each agent's link and its vehicle sign MAVLink (`vehicles.mavlink_signing`;
        `link`: the link word in use, if not the config's)."""
        v, link = self.vehicles, link or self.vehicles.link
        if v.mavlink_signing == "auto":
            return not self.bus.insecure and link == "pymavlink" and v.backend == "mock"
        return v.mavlink_signing == "on" and link == "pymavlink"

    def starts_enu_m(self) -> np.ndarray:
        return np.array([a.start_enu_m for a in self.agents], dtype=np.float64)

    def offsets_enu_m(self) -> np.ndarray:
        return np.array([a.offset_enu_m for a in self.agents], dtype=np.float64)


_UNION_TAGS = ("column", "sphere", "box", "prism")


def _loc_to_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in _UNION_TAGS or str(part).startswith(("tuple[", "function-", "step:")):
            continue  # pydantic's union-branch tags, not YAML keys
        else:
            out += ("." if out else "") + str(part)
    return out


def parse(data: Any, source: str = "config") -> FleetConfig:
    """Validate a parsed YAML document; raise ConfigError naming every problem's YAML path."""
    if not isinstance(data, dict):
        raise ConfigError([("", "the file must hold a mapping (version:, fleet:, agents:, ...)")],
                          source)
    if "version" not in data:
        raise ConfigError([("version", "missing; this reader understands version: 1")], source)
    if isinstance(data["version"], bool) or data["version"] != 1:
        raise ConfigError([("version", f"{data.get('version')!r} is not supported; use 1")],
                          source)
    try:
        cfg = FleetConfig.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key"
            problems.append((_loc_to_path(err["loc"]), msg))
        raise ConfigError(_dedupe(problems), source) from None
    from agents.checks import semantic_problems

    problems = semantic_problems(cfg)
    if problems:
        raise ConfigError(problems, source)
    return cfg


def load(path: str | Path) -> FleetConfig:
    """Read and validate a fleet file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError([("", f"cannot read: {exc.strerror}")], str(path)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError([("", f"not valid YAML: {where}{getattr(exc, 'problem', exc)}")],
                          str(path)) from None
    cfg = parse(data, str(path))
    d = cfg.security.keys_dir
    if d and not Path(d).expanduser().is_absolute():  # relative to the file, not to the caller
        cfg = cfg.model_copy(update={"security": SecurityConfig(
            keys_dir=str((path.parent / d).resolve()))})
    return cfg


def _dedupe(problems: list[tuple[str, str]]) -> list[tuple[str, str]]:
    seen, out = set(), []
    for p in problems:
        if p not in seen:
            seen.add(p)
            out.append(p)
    return out
