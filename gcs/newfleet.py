"""`gcs new-fleet`: write a fleet file for N drones, so that nobody writes a 100-drone YAML by
hand.

    gcs new-fleet --count N [--formation ring|grid|sphere|file --shape FILE] [--spacing M]
                  [--graph ring|knn:K|delaunay] [--starts grid|line] [--start-spacing M]
                  [--altitude M] [--name NAME] [--law predefined|finite] [--tf S]
                  --out FILE

What it decides, and why (the file's own comments say the same for the fleet written):
- **Slots.** The formation's shape, `spacing` apart: a ring, a square grid, a sphere (a
  Fibonacci lattice) or the points of a file. The predefined-time law puts the formation's
  centroid at the starts' centroid (the consensus point is the mean of q_i + v_i, and the
  offsets are centred), so the slots are placed there and each offset is v_i = c − slot_i.
- **Who flies to which slot.** The assignment of starts to slots that minimises the sum of
  squared distances (`scipy.optimize.linear_sum_assignment`). Under the predefined-time law
  without obstacles every virtual agent moves on a straight line with one common time base
  (e_v(t) = h_p(t) e_v(0)), which is the setting of concurrent assignment and planning
  (Turpin, Michael and Kumar, 2014): with that assignment, no two agents come closer than the
  starts' and slots' least separation over √2. So both are spaced at least √2 times the
  avoidance's reach (the safety ellipsoid's, dᵀEd < 1 + R_a²): the nominal paths never call
  on the avoidance, which stays the guard for what dynamics and delays add.
- **The graph.** Over the slots (neighbours in the shape): a ring in slot order, each slot's K
  nearest, or the Delaunay triangulation (the convex hull's for a sphere); unit weights; any
  part left unconnected is joined to its nearest other part.
- **Gains** that PX4 can follow: k_f·λ_max(L) ≤ 0.8 × 6 1/s (`agents.checks`), and t_f so
  that the time base's peak speed (1.5·d/t_f) stays within 80 % of the velocity limits.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agents.checks import PX4_STABLE_RATE_1_S
from agents.config import ConfigError, parse
from agents.control import graph as g
from agents.control.limits import VelocityLimits, tf_feasibility
from gcs.fleetshape import (
    FORMATIONS,
    FleetSpecError,
    assign,
    graph_edges,
    lambda_max,
    read_shape,
    scaled_separation,
    shape,
    start_layout,
)
from gcs.reach import mode_ratios, smallest_passing

FloatArray = NDArray[np.float64]
# the generated fleet's vehicles and avoidance (a live config's, docs/px4-response.md)
ELLIPSOID = {"a_m": 0.5, "b_m": 0.5, "c_m": 1.0, "security": 1.0}
LIMITS = {"max_horizontal_m_s": 3.0, "max_up_m_s": 2.0, "max_down_m_s": 1.0}
RATE_HZ = 50.0
RATE_SHARE = 0.8  # k_f·λ_max at most this share of PX4_STABLE_RATE_1_S (as high as is safe:
# a higher k_f brings the slow modes in sooner)
SPEED_SHARE = 0.8  # the time base's peak speed at most this share of the limits
MIN_TF_S = 5.0
MAX_TF_S = 120.0
MAX_LAG_CHECK = 3000  # agents: above this, PX4's lag at t_f is not computed (a dense
# eigendecomposition of the Laplacian: 1,000 agents take seconds)
MIN_ALTITUDE_M = 2.0  # no slot lower than this
SLOT_SPREAD = 1.5  # default slots this many times the least spacing apart (the pad: the least)


@dataclass
class Generated:
    text: str  # the fleet file
    n: int
    edges: int
    lam_max: float
    k_f: float
    tf_s: float
    min_sep_slots_m: float
    min_sep_starts_m: float
    longest_path_m: float


def k_f_cap(lam: float) -> float:
    """The largest k_f the generator gives a graph of λ_max `lam`."""
    return RATE_SHARE * PX4_STABLE_RATE_1_S / lam if lam > 0 else 1.0


# ---- the file -----------------------------------------------------------------------------
def generate(args: argparse.Namespace, argv: list[str] | None = None) -> Generated:
    n = args.count
    if n is None:
        if args.formation != "file":
            raise FleetSpecError("--count N is needed (or --formation file --shape FILE)")
        n = read_shape(args.shape).shape[0]
    if n < 1:
        raise FleetSpecError("--count must be at least 1")
    if args.name is not None and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", args.name):
        raise FleetSpecError(f"--name {args.name!r}: 1 to 64 letters, digits, _ or -")
    axes = (ELLIPSOID["a_m"], ELLIPSOID["b_m"], ELLIPSOID["c_m"])
    reach_s = math.sqrt(1.0 + ELLIPSOID["security"] ** 2)  # scaled: where avoidance acts
    need_s = math.sqrt(2.0) * reach_s  # starts and slots this far apart (scaled)
    least = math.ceil(need_s * max(axes[:2]) * 10.0 - 1e-9) / 10.0  # metres, side by side
    spacing = args.spacing if args.spacing is not None else SLOT_SPREAD * least
    if spacing <= 0 or not math.isfinite(spacing):
        raise FleetSpecError("--spacing must be a positive number of metres")
    rel = shape(args.formation, n, spacing, args.shape)
    if args.spacing is None and args.formation != "file":  # (a sphere's slots are also above
        # one another, where the ellipsoid reaches further): no closer than √2 × its reach
        sep = scaled_separation(rel, axes)
        if sep < need_s:
            rel = rel * (need_s / sep * 1.001)
    body = 0.25  # the fleet file's default body radius (agents[i].body_radius_m)
    if n > 1 and _least_gap_m(rel) <= 2.0 * body:
        raise FleetSpecError(f"two slots are {_least_gap_m(rel):.2f} m apart: drones of "
                             f"{body:g} m bodies there would touch (more than {2 * body:g} m "
                             "is needed)")
    for name, value in (("--tf", args.tf), ("--tolerance", args.tolerance)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise FleetSpecError(f"{name} must be a positive number")
    start_spacing = args.start_spacing if args.start_spacing is not None else least
    if start_spacing <= 0 or not math.isfinite(start_spacing):
        raise FleetSpecError("--start-spacing must be a positive number of metres")
    # the formation's centroid is the starts' centroid: at an altitude that keeps every slot
    # at least MIN_ALTITUDE_M up
    if not math.isfinite(args.altitude):
        raise FleetSpecError("--altitude must be a number of metres")
    centre_z = max(args.altitude, MIN_ALTITUDE_M - float(rel[:, 2].min()))
    lift = np.array([0.0, 0.0, centre_z])
    starts = start_layout(args.starts, n, start_spacing) + lift
    slots = rel + lift
    of = assign(starts, slots)  # the slot of each start (each agent)
    slot_of_agent = slots[of]
    offsets = starts.mean(axis=0) - slot_of_agent  # v_i = c − slot_i, c the starts' centroid
    sep_slots = scaled_separation(slots, axes)
    sep_starts = scaled_separation(starts, axes)
    # the graph over the slots, as edges between agents
    agent_of_slot = np.empty(n, np.int64)
    agent_of_slot[of] = np.arange(n)
    slot_edges = graph_edges(args.graph, slots)
    edges = sorted((min(int(agent_of_slot[a]), int(agent_of_slot[b])),
                    max(int(agent_of_slot[a]), int(agent_of_slot[b]))) for a, b in slot_edges)
    lam = lambda_max(n, edges)
    k_f = min(1.0, k_f_cap(lam))
    k_f = float(f"{k_f:.2g}") if k_f < 0.1 else math.floor(k_f * 100.0) / 100.0
    if k_f > k_f_cap(lam):  # (rounded up by the two digits): down a step
        k_f = float(f"{k_f * 0.99:.2g}")
    disp = slot_of_agent - starts
    limits = VelocityLimits(max_horizontal_m_s=LIMITS["max_horizontal_m_s"] * SPEED_SHARE,
                            max_up_m_s=LIMITS["max_up_m_s"] * SPEED_SHARE,
                            max_down_m_s=LIMITS["max_down_m_s"] * SPEED_SHARE)
    need_tf = tf_feasibility(disp, 1.0, limits).min_tf_s if n > 1 else 0.0
    tf = args.tf if args.tf is not None else max(MIN_TF_S, math.ceil(need_tf))
    longest = float(np.linalg.norm(disp, axis=1).max())
    lag_tf = None

    def render() -> tuple[str, object]:
        text = _render(args, argv, n, starts, offsets, edges, spacing, start_spacing, lam, k_f,
                       tf, need_tf, lag_tf, sep_slots, sep_starts, need_s, longest)
        try:  # what it wrote is a valid fleet file, or this is a bug
            import yaml

            return text, parse(yaml.safe_load(text), source=str(args.out))
        except ConfigError as exc:
            raise FleetSpecError(f"the fleet written would not be valid: {exc}") from None

    text, cfg = render()
    if args.tf is None and args.law == "predefined" and 2 <= n <= MAX_LAG_CHECK:
        # PX4's velocity response lags the command: (32) then leaves a residual at t_f that
        # a longer t_f shrinks (gcs.reach, what `gcs check` judges): the shortest t_f that
        # brings the shape within the simulator's tolerance on that response
        tol = cfg.simulation.tolerance_m
        at_tf = LagResidual(cfg)
        lam2 = float(at_tf.lams[1])
        if at_tf(tf) > tol:
            found = smallest_passing(lambda x: at_tf(x) <= tol, tf, MAX_TF_S)
            if found is None:
                ratio = lam2 / lam
                why = (f"its slowest mode, k_f·λ₂ = {k_f:g} × {lam2:.3g}, is too slow, and k_f "
                       f"is capped by λ_max (k_f·λ_max ≤ {k_f_cap(1.0):g} 1/s), so what helps "
                       f"is a larger λ₂/λ_max (here {ratio:.3g}; random:6 has about 0.15)"
                       if ratio < 0.3 else
                       f"k_f = {k_f:g}, which λ_max = {lam:.3g} caps: a graph with fewer edges "
                       "per agent (random:6) lets k_f be larger")
                raise FleetSpecError(f"no t_f up to {MAX_TF_S:g} s brings this graph's "
                                     f"formation within {tol:g} m on PX4's response: {why}")
            lag_tf = math.ceil(found)
            tf = max(tf, lag_tf)
            text, cfg = render()
    return Generated(text, n, len(edges), lam, k_f, tf, _least_gap_m(slots),
                     _least_gap_m(starts), longest)


class LagResidual:
    """The formation error at t_f of `cfg`'s predefined law flown through PX4's linear
    velocity response, mode by mode (`gcs.reach.reach`'s computation with the Laplacian
    decomposed once, and only t_f's row evaluated: a thousand agents in seconds)."""

    def __init__(self, cfg) -> None:
        from agents.assemble import graph_csr
        from agents.control.consensus import virtual_positions

        lap = g.laplacian_dense(graph_csr(cfg))
        self.lams, self.vecs = np.linalg.eigh(0.5 * (lap + lap.T))
        qv = virtual_positions(cfg.starts_enu_m(), cfg.offsets_enu_m())
        self.coef = self.vecs.T @ (qv - qv.mean(axis=0))  # (N,3): each mode's share
        self.k_f, self.rate = cfg.control.predefined.k_f, cfg.control.rate_hz

    def __call__(self, tf_s: float) -> float:
        t, r_h, r_z = mode_ratios(self.lams, self.k_f, tf_s, self.rate, "px4",
                                  tf_s + 1.0 / self.rate)
        k = min(int(np.searchsorted(t, tf_s)), len(t) - 1)
        rows = [max(k - 1, 0), k]
        err = []
        for i in rows:
            d = np.stack([self.vecs @ (r_h[i] * self.coef[:, 0]),
                          self.vecs @ (r_h[i] * self.coef[:, 1]),
                          self.vecs @ (r_z[i] * self.coef[:, 2])], axis=1)
            err.append(float(np.linalg.norm(d, axis=1).max()))
        e = float(np.interp(tf_s, t[rows], err)) if rows[0] != rows[1] else err[-1]
        return e if math.isfinite(e) else math.inf


def _num(x: float) -> str:
    """x to the millimetre, shortest: 1.5, -0.25, 0.0 (never -0.0)."""
    s = f"{round(float(x), 3) + 0.0:.3f}".rstrip("0")
    return s + "0" if s.endswith(".") else s


def _v(x: FloatArray) -> str:
    return "[" + ", ".join(_num(c) for c in x) + "]"


def _least_gap_m(points: FloatArray) -> float:
    if points.shape[0] < 2:
        return math.inf
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=2)
    return float(d[:, 1].min())


def _render(args, argv, n, starts, offsets, edges, spacing, start_spacing, lam, k_f, tf,
            need_tf, lag_tf, sep_slots, sep_starts, need_s, longest) -> str:
    name = args.name or f"fleet-{n}"
    sep_slots_m = _least_gap_m(starts.mean(axis=0) - offsets)
    lo = np.minimum(starts.min(axis=0), (starts.mean(axis=0) - offsets).min(axis=0)) - 5.0
    hi = np.maximum(starts.max(axis=0), (starts.mean(axis=0) - offsets).max(axis=0)) + 5.0
    cmd = "gcs new-fleet " + " ".join(shlex.quote(a) for a in (argv or []))
    law = args.law
    warn = ""
    if min(sep_slots, sep_starts) < need_s - 1e-9:
        warn = (f"# NOTE: the {'slots' if sep_slots < sep_starts else 'starts'} are closer "
                f"than √2 × the avoidance's reach\n#   ({min(sep_slots, sep_starts):.2f} "
                f"against {need_s:.2f} in the ellipsoid's metric): the nominal paths may call on\n"
                "#   the avoidance; a larger --spacing or --start-spacing keeps them apart.\n")
    lines = [
        f"# {n} drones, a {args.formation} formation, written by:",
        f"#   {cmd}",
        (f"# Slots as the file places them (least gap {sep_slots_m:.2f} m), starts "
         if args.formation == "file" else f"# Slots {spacing:g} m apart, starts ")
        + f"{start_spacing:g} m apart ({args.starts}); each start flies to the slot",
        "# of least total squared distance, on straight synchronized paths under the "
        "predefined-time",
        f"# law (the paths' least separation ≥ the starts' and slots' / √2; longest path "
        f"{longest:.1f} m)" + (".\n# (law finite: its paths are neither straight nor "
                               "synchronized;\n# that bound is the predefined law's, not its.)"
                               if args.law == "finite" else "."),
        f"# Graph: {args.graph} over the slots, {len(edges)} edges, λ_max(L) = {lam:.2f}; "
        f"k_f = {k_f:g} (k_f·λ_max = {k_f * lam:.2f} 1/s,",
        f"# PX4's velocity loop follows up to {PX4_STABLE_RATE_1_S:g}); t_f = {tf:g} s (the "
        f"time base's peak speed within {SPEED_SHARE:.0%} of",
        f"# the limits needs ≥ {need_tf:.1f} s" + (
            f"; on PX4's lagging response the shape is within tolerance\n# at t_f from "
            f"{lag_tf:g} s)." if lag_tf is not None else ")." if n <= MAX_LAG_CHECK else
            f";\n# above {MAX_LAG_CHECK} agents PX4's lag at t_f is not computed: gcs sim shows "
            "it)."),
        "# Check it: gcs check FILE; fly it offline: gcs sim FILE --out DIR.",
        warn.rstrip("\n"),
        "version: 1",
        "fleet:",
        f"  name: {json.dumps(name)}",  # (JSON's quoting is YAML's)
        "  datum: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}",
        "agents:  # start q_i(0); offset v_i of (21): q_vi = q_i + v_i, the slot is c − v_i",
    ]
    lines += [f"  - {{id: {k + 1}, start_enu_m: {_v(starts[k])}, offset_enu_m: {_v(offsets[k])}}}"
              for k in range(n)]
    lines += ["graph:", "  edges: [" + ", ".join(f"[{a + 1}, {b + 1}]" for a, b in edges) + "]"]
    lines += [
        "control:",
        f"  law: {law}",
        "  avoidance: seed  # the seed's one most urgent obstacle (cheap at any N)",
        f"  predefined: {{k_f: {k_f:g}, tf_s: {tf:g}}}",
        "  finite: {k: 0.3}",
        "  lambda: 5.0  # the avoidance's gain (the seed's): 2.0 let a 1,000-drone grid touch",
        "  security_distance_m: 1.0",
        "  agent_ellipsoid: {" + ", ".join(f"{k}: {v:g}" for k, v in ELLIPSOID.items()) + "}",
        "  sensing_range_m: 3.0",
        f"  rate_hz: {RATE_HZ:g}",
        "  velocity_limits: {" + ", ".join(f"{k}: {v:g}" for k, v in LIMITS.items()) + "}",
        "simulation:",
        f"  dt_s: {0.005 if n <= 200 else 0.01:g}",
        f"  duration_s: {tf + 10:g}",
        "  dynamics: px4",
        f"  tolerance_m: {args.tolerance:g}",
        "vehicles:",
        "  backend: mock",
        "  link: pymavlink",
        "runtime:",
        "  on_exit: land",
        "  start_tolerance_m: 0.3",
        "  goto_speed_m_s: 1.0",
        f"  geofence: {{min_enu_m: {_v(np.r_[lo[:2], -0.5])}, max_enu_m: {_v(hi)}}}",
    ]
    return "\n".join(x for x in lines if x) + "\n"


def add_parser(sub) -> None:
    p = sub.add_parser("new-fleet", help="write a fleet file for N drones: starts, a "
                       "formation, a connected graph and gains that pass `gcs check`")
    p.add_argument("--count", type=int, help="drones (default with --formation file: the "
                   "file's points)")
    p.add_argument("--formation", choices=FORMATIONS, default="ring")
    p.add_argument("--shape", type=Path, help="with --formation file: one `x y z` per line")
    p.add_argument("--spacing", type=float, help="metres between neighbouring slots (default: "
                   "1.5 × the least that keeps the paths apart, √2 × the avoidance's reach)")
    p.add_argument("--graph", default="random:6", help="ring, knn:K, delaunay or random:K, or "
                   "several joined by + (default random:6: an expander, whose slowest "
                   "consensus mode does not slow down with N)")
    p.add_argument("--starts", choices=["grid", "line"], default="grid",
                   help="where the drones begin (default: a square pad)")
    p.add_argument("--start-spacing", type=float, help="metres between starts (default: the "
                   "least that keeps the paths apart)")
    p.add_argument("--altitude", type=float, default=3.0, help="the formation's centre, "
                   "metres up (raised so that no slot is below 2 m)")
    p.add_argument("--law", choices=["predefined", "finite"], default="predefined")
    p.add_argument("--tf", type=float, help="t_f, seconds (default: the shortest that the "
                   "limits and PX4's response allow within --tolerance)")
    p.add_argument("--tolerance", type=float, default=0.1, help="metres: the formation is "
                   "formed within this of its shape (simulation.tolerance_m; default %(default)s)")
    p.add_argument("--name", help="fleet name (default fleet-N)")
    p.add_argument("--out", type=Path, required=True, help="the fleet file to write")
    p.add_argument("--force", action="store_true", help="overwrite --out")


def new_fleet_command(args: argparse.Namespace, argv: list[str] | None, console) -> int:
    if args.out.exists() and not args.force:
        console.print(f"[red]{args.out} exists[/]: --force overwrites it", highlight=False)
        return 2
    try:
        got = generate(args, argv)
    except FleetSpecError as exc:
        console.print(f"[bold red]cannot write the fleet[/]: {exc}", highlight=False)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(got.text)
    console.print(
        f"[green]wrote[/] {args.out}: {got.n} drones, {got.edges} edges (λ_max {got.lam_max:.2f}),"
        f" k_f {got.k_f:g}, t_f {got.tf_s:g} s; least separation {got.min_sep_slots_m:.2f} m "
        f"between slots and {got.min_sep_starts_m:.2f} m between starts; longest path "
        f"{got.longest_path_m:.1f} m. Next: gcs check {args.out}", highlight=False)
    return 0
