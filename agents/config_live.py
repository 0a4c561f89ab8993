"""The fleet file's live side: the vehicles, the neighbour bus, the agents' runtime (part of
the schema of agents/config.py, which re-exports every model here)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, Strict, field_validator, model_validator

from agents.config_base import PositiveFloat, Vec3, _Strict

# the formation tolerance of vehicles with PX4 SIH's estimate noise (or the mock's model of it,
# `sitl_mock.noise`): their reported positions wander 0.1-0.3 m about the truth, and a fleet
# holding its formation on PX4 SIH reports 0.2-0.3 m (docs/px4-sitl.md); as configs/px4_sitl.yaml
NOISE_FLOOR_M = 0.4
# the parameters `vehicles.mock_airframe` may set: the mock's px4 dynamics model's
# (sitl_mock/px4model.py); each > 0, the dead time ≥ 0
MOCK_AIRFRAME_PARAMS = ("kp_xy_1_s", "ki_xy_1_s2", "kd_xy", "tau_accel_s", "drag_1_s",
                        "tilt_max_deg", "tau_z_s", "dead_time_z_s", "xy_vel_max_m_s",
                        "z_vel_max_up_m_s", "z_vel_max_dn_m_s")


class ResponseConfig(_Strict):
    """The vehicles' velocity response that `law: tracking` inverts. The defaults are PX4's
    offboard response (multicopter, default gains) as fitted to PX4 SIH (docs/px4-response.md):
    horizontal velocity PID kp/ki/kd, attitude lag tau_accel_s, linear drag; vertical first
    order tau_z_s with a dead time. `first-order` is v' = (u − v)/tau_s on every axis;
    `ideal` flies the command. `identify`: each agent measures its own vehicle's response at
    its start instead, before it reports ready (a doublet of `identify_amplitude_m_s`
    horizontally, then vertically, and a fit of this model family: agents/identify.py); these
    numbers are then the starting guess, and what is flown if the fit does not hold up."""

    model: Literal["px4", "first-order", "ideal"] = "px4"
    identify: bool = False
    identify_amplitude_m_s: Annotated[float, Strict(), Field(gt=0, le=1.0)] = 0.25
    kp_xy_1_s: PositiveFloat = 1.8
    ki_xy_1_s2: PositiveFloat = 0.4
    kd_xy: Annotated[float, Strict(), Field(ge=0)] = 0.2
    tau_accel_s: PositiveFloat = 0.246
    drag_1_s: Annotated[float, Strict(), Field(ge=0)] = 1.054
    tau_z_s: PositiveFloat = 0.20
    dead_time_z_s: Annotated[float, Strict(), Field(ge=0, le=1)] = 0.055
    tau_s: PositiveFloat = 0.3


class VehiclesConfig(_Strict):
    """Where each agent's vehicle is and how to reach it."""

    backend: Literal["mock", "px4_sitl", "mavlink"] = "mock"
    link: Literal["pymavlink", "mavsdk"] = "pymavlink"
    # the agent listens here for its vehicle (PX4 SITL convention: 14540 + instance);
    # {port} is replaced by base_port + instance (PX4 SITL sends instances from 9 on to
    # base_port + 9, so at most 10 per machine; the mock gives every vehicle its own port)
    url: str = "udpin://127.0.0.1:{port}"
    base_port: int = Field(14540, ge=1, le=65535)
    first_instance: int = Field(0, ge=0)  # agents[k] flies instance first_instance + k
    health_timeout_s: PositiveFloat = 30.0
    vehicle_timeout_s: PositiveFloat = 1.5  # no telemetry for this long: the vehicle is lost
    mock_boot_time_s: PositiveFloat = 4.0  # the mock's time to pass preflight checks
    mock_noise_seed: int | None = None  # PX4 SIH-like estimate errors in the mock, seeded; off
    # the mock's vehicles fly this response rather than PX4's fitted one (parameters of the
    # mock's dynamics model, `python -m sitl_mock --airframe`: e.g. {tau_accel_s: 0.4} for a
    # heavier frame); what `response.identify` measures
    mock_airframe: dict[str, float] = Field(default_factory=dict)
    # the vehicles' own position noise: a live run's formation tolerance is at least this
    # (PX4 SIH's simulated GPS puts ~0.1-0.3 m under any formation error, docs/px4-response.md)
    tolerance_floor_m: float = Field(0.0, ge=0.0)
    # what the agent sets PX4's offboard-loss failsafe to at connect (NAV_RCL_ACT and
    # COM_OBL_RC_ACT): hold (stay put, where the fleet still sees it), land (in place), or
    # keep (leave the vehicle's own setting, PX4's default being RTL: a climb and a flight
    # home straight through the fleet)
    offboard_loss: Literal["hold", "land", "keep"] = "hold"
    # MAVLink 2 message signing between each agent's link and its vehicle, with a key per
    # vehicle in security.keys_dir: auto is on where it can be (bus security on, the pymavlink
    # link, the mock, which gcs launch provisions); on also for PX4, provisioned beforehand
    # (docs/security.md); MAVSDK cannot sign
    mavlink_signing: Literal["auto", "on", "off"] = "auto"
    response: ResponseConfig = ResponseConfig()  # what `law: tracking` assumes of the vehicles

    @field_validator("mock_airframe")
    @classmethod
    def _airframe(cls, v: dict[str, float]) -> dict[str, float]:
        for k, x in v.items():
            if k not in MOCK_AIRFRAME_PARAMS:
                raise ValueError(f"unknown parameter {k!r}; the mock's model has "
                                 f"{', '.join(MOCK_AIRFRAME_PARAMS)}")
            low_ok = x >= 0.0 if k in ("dead_time_z_s", "kd_xy", "drag_1_s") else x > 0.0
            if not (low_ok and x < 1e6) or (k == "tilt_max_deg" and x >= 90.0):
                raise ValueError(f"{k}: {x} is out of range")
        return v

    def live_tolerance_m(self, tolerance_m: float, noisy: bool | None = None) -> float:
        """The tolerance a live run is judged at: at least `tolerance_floor_m`, and at least
        NOISE_FLOOR_M where the vehicles' estimates are noisy (`noisy`; by default, where the
        mock's PX4 SIH-like noise is on: `mock_noise_seed`)."""
        if noisy is None:
            noisy = self.backend == "mock" and self.mock_noise_seed is not None
        return max(tolerance_m, self.tolerance_floor_m, NOISE_FLOOR_M if noisy else 0.0)

    def instance_of(self, index: int) -> int:
        return self.first_instance + index

    def agent_port(self, instance: int) -> int:
        """The port the vehicle of `instance` sends its onboard link to."""
        return self.base_port + (instance if self.backend == "mock" else min(instance, 9))

    def url_for(self, index: int) -> str:
        inst = self.instance_of(index)
        return self.url.format(port=self.agent_port(inst), instance=inst)


class BusConfig(_Strict):
    """The neighbour bus (Zenoh): endpoints as Zenoh locators, e.g. tcp/127.0.0.1:7447."""

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    # a Zenoh session namespace: every key this fleet's sessions use is under it, so fleets
    # that share a router or a network never hear each other (`gcs launch` gives each launch
    # its own, run-<hex>, in the run directory's config.yaml)
    namespace: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")
    status_hz: PositiveFloat = 4.0
    neighbour_timeout_s: PositiveFloat = 0.5  # older beacons: the neighbour is silent
    # an agent host hears its drones' graph neighbours and every drone within reach_m of one
    # of its drones, by a spatial cell in the key (agents/bus/cells.py); reach_m may only
    # widen what the sensing range and speed limits need (`cells.default_reach_m`)
    reach_m: PositiveFloat | None = None
    hear_all: bool = False  # every host hears every beacon (traffic grows as N²)
    # security off: fleet commands unsigned, beacons unsealed, anyone on the bus can steer the
    # fleet (a warning at every start); on (the default), commands must be signed by the
    # operator's key and beacons sealed by a session their agents' keys endorse
    # (`security.keys_dir`, agents/signed.py, agents/beaconseal.py)
    insecure: bool = False
    # Zenoh over TLS with client certificates from the fleet's CA, and access control at the
    # ground's router (agents/bus/tls.py): a process without a certificate cannot connect, an
    # agent's may put only its own agents' keys. Endpoints are then tls/...; an agent host is
    # then always a client of its router (whatever `mode` says), so nothing goes around it.
    # Unset (the default): `gcs launch` flies its own router over TLS (`launch_tls`) unless
    # the bus is insecure, scouts by multicast, listens where the file says, or the agents
    # are on other machines (`--remote-agents`: they read this file, which must then say
    # `tls: true` itself, with `gcs router --config` on each machine); processes
    # started from this file by hand take it as off, as their tcp/ endpoints say
    tls: bool | None = None

    def launch_tls(self, remote_agents: bool = False) -> bool:
        """Whether `gcs launch` flies this bus over TLS: `tls` where set, else on unless
        insecure, multicast, the launch's router endpoint given in `listen`, or remote
        agents."""
        if self.tls is not None:
            return self.tls
        return not (self.insecure or self.multicast_scouting or self.listen or remote_agents)

    @model_validator(mode="after")
    def _tls_needs_security(self):
        if self.tls and self.insecure:  # (an unset tls is never on with these)
            raise ValueError("bus.tls with bus.insecure: TLS needs the fleet's keys, which "
                             "insecure turns off; drop one of them")
        if self.tls and not all(e.startswith("tls/") for e in [*self.listen, *self.connect]):
            raise ValueError("bus.tls: every endpoint is tls/HOST:PORT")
        if self.tls and self.multicast_scouting:
            raise ValueError("bus.tls with bus.multicast_scouting: members are given their "
                             "router, never discovered")
        return self


class SecurityConfig(_Strict):
    """Where the fleet's keys are (agents/keys.py; never in this file): a directory, relative
    to this file's, or absolute. Default: $FLEETGCS_KEYS/<fleet name>, else
    ~/.local/share/fleetgcs/keys/<fleet name>. `gcs keys init CONFIG` makes them, as does
    `gcs launch` on first use."""

    keys_dir: str | None = None


class Geofence(_Strict):
    min_enu_m: Vec3
    max_enu_m: Vec3


class RuntimeConfig(_Strict):
    """The live agent's lifecycle and safety settings."""

    on_exit: Literal["hold", "land"] = "land"  # what SIGTERM/SIGINT leaves the vehicle in
    start_tolerance_m: PositiveFloat = 0.3  # at its start position within this: ready
    goto_speed_m_s: PositiveFloat = 1.0
    hold_s: Annotated[float, Strict(), Field(ge=0)] = 3.0  # after convergence (gcs launch)
    # every command safe to be frozen with for this long (agents/control/freeze.py): a stalled
    # agent's vehicle flies its last setpoint until PX4's offboard loss (1 s) and then brakes;
    # the command's closing speed toward each obstacle and agent is cut so that flown
    # straight for this long it reaches none (convex obstacles only). 0: off
    freeze_safe_s: Annotated[float, Strict(), Field(ge=0, le=10)] = 0.0
    geofence: Geofence | None = None
