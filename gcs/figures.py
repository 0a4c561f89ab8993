"""The PNGs of a simulated run: the seed's Section 4 figures (Figs. 2–11) for any fleet.

`write_figures(result, cfg, out_dir)` writes six files and returns their paths:

* ``trajectories_3d.png``  3-D trajectories q_i(t) with the obstacles in their real shapes,
  start (asterisk) and final (dot) positions and the graph's edges at the final positions
  (the seed's Figs. 4a, 7a);
* ``trajectories_top.png`` the same seen from above (x–y), obstacle footprints filled and the
  security distance R drawn dashed around them (Figs. 2d–f, 4b, 7b, 9);
* ``virtual_agents.png``   q_vi(t) per axis with the consensus value q_v* (Figs. 3, 6, 11);
* ``velocities.png``       commanded velocities u_i(t) per axis (Figs. 5, 8, 10);
* ``formation_error.png``  max_i ‖q_vi − mean(q_v)‖ on a log axis, with the tolerance;
* ``transition.png``       the avoidance transition h_i(t) ∈ [0, 1], one row per agent.

Positions are in the fleet ENU frame (m, z up), velocities in m/s, times in s from the
formation start. Large fleets are thinned for drawing only: at most `MAX_AGENTS` agents'
series (evenly spread over the fleet; the titles say so) and at most `MAX_SAMPLES` samples
per series. Uses matplotlib's Agg backend; every figure is closed after saving.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Polygon
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from numpy.typing import NDArray

from agents.assemble import obstacle_shape
from agents.config import FleetConfig
from gcs.metrics import convergence_time, formation_error
from gcs.trajectory import FIGURES, SimResult

FloatArray = NDArray[np.float64]
MAX_AGENTS = 20  # agents' series drawn at most
MAX_SAMPLES = 4000  # samples per time series drawn at most
DPI = 120
OBSTACLE_FACE = "0.55"  # grey
OBSTACLE_EDGE = "0.3"
AXES = ("x", "y", "z")


def _agent_indices(n: int) -> NDArray[np.int64]:
    """Indices of the agents whose series are drawn: all, or MAX_AGENTS spread evenly."""
    if n <= MAX_AGENTS:
        return np.arange(n, dtype=np.int64)
    return np.unique(np.linspace(0, n - 1, MAX_AGENTS).round().astype(np.int64))


def _sample_indices(t_n: int) -> NDArray[np.int64]:
    """Indices of the samples drawn: all, or MAX_SAMPLES spread evenly (first and last kept)."""
    if t_n <= MAX_SAMPLES:
        return np.arange(t_n, dtype=np.int64)
    return np.unique(np.linspace(0, t_n - 1, MAX_SAMPLES).round().astype(np.int64))


def _colours(n: int) -> list:
    """One colour per drawn agent, the same in every figure."""
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(k % cmap.N) for k in range(n)]


def _title(result: SimResult, cfg: FleetConfig, what: str, n_shown: int) -> str:
    law = cfg.control.law
    if law == "predefined":
        law_txt = f"predefined-time law (t_f = {cfg.control.predefined.tf_s:g} s)"
    elif law == "tracking":
        law_txt = (f"tracking law (t_f = {cfg.control.tracking.tf_s:g} s, "
                   f"{cfg.vehicles.response.model} response)")
    else:
        law_txt = f"finite-time law (k = {cfg.control.finite.k:g})"
    n = result.ids.size
    shown = f" — {n_shown} of {n} agents shown" if n_shown < n else ""
    how = (f"flown {result.dynamics[len('live'):].strip(' ()') or ''} (reported positions)"
           if result.dynamics.startswith("live") else f"{result.dynamics} dynamics")
    return f"{what}\n{law_txt}, {how}, fleet {cfg.fleet.name}{shown}"


def _tf(cfg: FleetConfig) -> float | None:
    return cfg.control.tf_s


def _mark_tf(ax, tf: float | None, t_end: float) -> None:
    if tf is not None and tf <= t_end:
        ax.axvline(tf, color="k", ls=":", lw=1.0, label=f"t_f = {tf:g} s")


def _legend_right(fig, ax, n_entries: int) -> None:
    """The agents' legend outside the axes, to the right."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
              ncol=1 if n_entries <= 12 else 2, frameon=False)


# ----- obstacle geometry ----------------------------------------------------------------------
def _z_extent(ob, zlim: tuple[float, float]) -> tuple[float, float]:
    """An extrusion's z range clipped to the plot's (z_max 1e6 means "to the sky")."""
    return max(ob.z_min_m, zlim[0]), min(ob.z_max_m, zlim[1])


def _footprint(ob) -> FloatArray | None:
    """The polygon footprint (K,2) of a box or prism; None for round obstacles."""
    if ob.type == "box":
        (x0, y0, _), (x1, y1, _) = ob.min_enu_m, ob.max_enu_m
        return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=np.float64)
    if ob.type == "prism":
        return np.asarray(ob.vertices_xy_m, dtype=np.float64)
    return None


def _bounds(ob) -> tuple[FloatArray, FloatArray]:
    """Axis-aligned bounds (lo (3,), hi (3,)) of an obstacle; z may be huge for columns."""
    if ob.type == "sphere":
        c = np.asarray(ob.center_enu_m, dtype=np.float64)
        return c - ob.radius_m, c + ob.radius_m
    if ob.type == "column":
        c = np.asarray(ob.center_xy_m, dtype=np.float64)
        return (np.r_[c - ob.radius_m, ob.z_min_m], np.r_[c + ob.radius_m, ob.z_max_m])
    if ob.type == "box":
        return np.asarray(ob.min_enu_m, np.float64), np.asarray(ob.max_enu_m, np.float64)
    foot = _footprint(ob)
    return np.r_[foot.min(axis=0), ob.z_min_m], np.r_[foot.max(axis=0), ob.z_max_m]


def _limits(q: FloatArray, cfg: FleetConfig, grow_m: float = 0.0) -> tuple[FloatArray, FloatArray]:
    """Plot limits (lo (3,), hi (3,)) holding the drawn trajectories and the obstacles.

    `grow_m` widens each obstacle's x–y bounds (the security ring of the top view).
    """
    pts = q.reshape(-1, 3)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    for ob in cfg.obstacles:
        b_lo, b_hi = _bounds(ob)
        b_lo, b_hi = b_lo - grow_m, b_hi + grow_m
        lo[:2], hi[:2] = np.minimum(lo[:2], b_lo[:2]), np.maximum(hi[:2], b_hi[:2])
        if ob.type in ("sphere", "box"):  # finite heights count; columns/prisms are clipped
            lo[2], hi[2] = min(lo[2], b_lo[2]), max(hi[2], b_hi[2])
    lo[2] = min(lo[2], 0.0)  # show the ground
    pad = 0.05 * max(float((hi - lo).max()), 1.0)
    return lo - pad, hi + pad


def _draw_obstacle_3d(ax, ob, zlim: tuple[float, float]) -> None:
    kw = {"color": OBSTACLE_FACE, "alpha": 0.35, "linewidth": 0, "shade": True}
    if ob.type == "sphere":
        u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 32), np.linspace(0, np.pi, 16))
        c, r = ob.center_enu_m, ob.radius_m
        ax.plot_surface(c[0] + r * np.cos(u) * np.sin(w), c[1] + r * np.sin(u) * np.sin(w),
                        c[2] + r * np.cos(w), **kw)
        return
    z0, z1 = _z_extent(ob, zlim) if ob.type != "box" else (ob.min_enu_m[2], ob.max_enu_m[2])
    if z1 <= z0:
        return
    if ob.type == "column":
        th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 32), np.array([z0, z1]))
        (cx, cy), r = ob.center_xy_m, ob.radius_m
        ax.plot_surface(cx + r * np.cos(th), cy + r * np.sin(th), z, **kw)
        return
    foot = _footprint(ob)
    nxt = np.roll(foot, -1, axis=0)
    sides = [[(*a, z0), (*b, z0), (*b, z1), (*a, z1)] for a, b in zip(foot, nxt, strict=True)]
    caps = [[(*p, z) for p in foot] for z in (z0, z1)]
    ax.add_collection3d(Poly3DCollection(sides + caps, facecolor=OBSTACLE_FACE, alpha=0.35,
                                         edgecolor=OBSTACLE_EDGE, linewidth=0.4))


def _draw_obstacle_top(ax, ob, security_m: float) -> None:
    """A filled footprint and, dashed, the footprint grown by the security distance."""
    face = {"facecolor": OBSTACLE_FACE, "edgecolor": OBSTACLE_EDGE, "alpha": 0.8, "zorder": 1}
    ring = {"fill": False, "edgecolor": OBSTACLE_EDGE, "ls": "--", "lw": 0.8, "zorder": 1}
    if ob.type in ("column", "sphere"):
        c = ob.center_xy_m if ob.type == "column" else ob.center_enu_m[:2]
        ax.add_patch(Circle(c, ob.radius_m, **face))
        ax.add_patch(Circle(c, ob.radius_m + security_m, **ring))
    else:
        foot = _footprint(ob)
        ax.add_patch(Polygon(foot, closed=True, **face))
        # the ring is the level set {d = R} of the footprint's distance, at mid-height
        lo, hi = foot.min(axis=0) - 1.5 * security_m, foot.max(axis=0) + 1.5 * security_m
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 160), np.linspace(lo[1], hi[1], 160))
        z0, z1 = _z_extent(ob, (-1e6, 1e6)) if ob.type == "prism" else (
            ob.min_enu_m[2], ob.max_enu_m[2])
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.5 * (z0 + z1))])
        d = obstacle_shape(ob).nearest(pts).signed.reshape(gx.shape)
        ax.contour(gx, gy, d, levels=[security_m], colors=[OBSTACLE_EDGE], linestyles="--",
                   linewidths=0.8, zorder=1)
    if ob.name:
        lo, hi = _bounds(ob)
        ax.annotate(ob.name, (0.5 * (lo[0] + hi[0]), hi[1]), textcoords="offset points",
                    xytext=(0, 4), ha="center", fontsize=7, color="0.25")


# ----- the figures ----------------------------------------------------------------------------
def _fig_3d(path, r, cfg, ai, ti, cols, labels) -> None:
    q = r.q[ti[:, None], ai]
    lo, hi = _limits(q, cfg)
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    for ob in cfg.obstacles:
        _draw_obstacle_3d(ax, ob, (lo[2], hi[2]))
    for k in range(ai.size):
        ax.plot(q[:, k, 0], q[:, k, 1], q[:, k, 2], color=cols[k], lw=1.3, label=labels[k])
        ax.scatter(*q[0, k], marker="*", s=70, color=cols[k])
        ax.scatter(*q[-1, k], marker="o", s=25, color=cols[k], edgecolor="k", linewidth=0.5)
    if r.ids.size <= MAX_AGENTS:  # the formation reached: the graph's edges at the end
        for i, j in cfg.edge_indices()[0]:
            seg = r.q[-1, [i, j]]
            ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color="k", lw=0.6, alpha=0.5)
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]),
           xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    span = hi - lo
    ax.set_box_aspect((span[0], span[1], max(span[2], 0.4 * max(span[0], span[1]))))
    what = "Trajectories (* start, ● end" + (
        ", thin lines: graph edges at the end)" if r.ids.size <= MAX_AGENTS else ")")
    ax.set_title(_title(r, cfg, what, ai.size), fontsize=10)
    _legend_right(fig, ax, ai.size)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _fig_top(path, r, cfg, ai, ti, cols, labels) -> None:
    q = r.q[ti[:, None], ai]
    lo, hi = _limits(q, cfg, grow_m=cfg.control.security_distance_m)
    fig, ax = plt.subplots(figsize=(8, 7))
    for ob in cfg.obstacles:
        _draw_obstacle_top(ax, ob, cfg.control.security_distance_m)
    for k in range(ai.size):
        ax.plot(q[:, k, 0], q[:, k, 1], color=cols[k], lw=1.3, label=labels[k], zorder=2)
        ax.plot(*q[0, k, :2], marker="*", ms=10, color=cols[k], zorder=3)
        ax.plot(*q[-1, k, :2], marker="o", ms=5, color=cols[k], mec="k", mew=0.5, zorder=3)
    ax.plot([], [], color=OBSTACLE_EDGE, ls="--", lw=0.8,
            label=f"R = {cfg.control.security_distance_m:g} m")
    ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), xlabel="x (m)", ylabel="y (m)",
           aspect="equal")
    ax.grid(alpha=0.3)
    ax.set_title(_title(r, cfg, "Top view (* start, ● end; dashed: security distance)",
                        ai.size), fontsize=10)
    _legend_right(fig, ax, ai.size + 1)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _fig_per_axis(path, r, cfg, ai, ti, cols, labels, which: str) -> None:
    """virtual_agents.png (which="q_v") or velocities.png (which="u")."""
    t = r.t[ti]
    data = (r.q_v if which == "q_v" else r.u)[ti[:, None], ai]
    star = r.q_v[-1].mean(axis=0)  # the consensus value, over the whole fleet
    tf = _tf(cfg)
    fig, axs = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for a, ax in enumerate(axs):
        for k in range(ai.size):
            ax.plot(t, data[:, k, a], color=cols[k], lw=1.2, label=labels[k])
        if which == "q_v":
            ax.axhline(star[a], color="k", ls="--", lw=0.9)
            ax.annotate(f"$q_{{v_{AXES[a]}}}^* = {star[a]:.2f}$", (t[-1], star[a]),
                        xytext=(-4, 4), textcoords="offset points", ha="right", fontsize=9)
            ax.set_ylabel(f"$q_{{v_{AXES[a]}}}$ (m)")
        else:
            ax.axhline(0.0, color="0.6", lw=0.6)
            ax.set_ylabel(f"$u_{AXES[a]}$ (m/s)")
        _mark_tf(ax, tf, t[-1])
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("t (s)")
    what = "Virtual agents $q_{v_i} = q_i + v_i$" if which == "q_v" else \
        "Commanded velocities $u_i$ (ENU)"
    axs[0].set_title(_title(r, cfg, what, ai.size), fontsize=10)
    _legend_right(fig, axs[0], ai.size + (tf is not None))
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _fig_error(path, r, cfg, ti, tol: float) -> None:
    t = r.t[ti]
    err = formation_error(r.q_v[ti])  # over every agent, not only the drawn ones
    tiny = max(float(err[err > 0].min()) if np.any(err > 0) else 1e-12, 1e-15)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.semilogy(t, np.maximum(err, tiny), color="C0", lw=1.4, label="formation error")
    ax.axhline(tol, color="C3", ls="--", lw=1.0, label=f"tolerance {tol:g} m")
    _mark_tf(ax, _tf(cfg), t[-1])
    conv = convergence_time(t, err, tol)
    if conv is not None:
        ax.plot(conv, tol, "o", color="C3", ms=5, label=f"within tolerance from {conv:.2f} s")
    ax.set(xlabel="t (s)", ylabel=r"$\max_i \|q_{v_i} - \bar q_v\|$ (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(_title(r, cfg, "Formation error", r.ids.size), fontsize=10)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _fig_transition(path, r, cfg, ai, ti, cols, labels) -> None:
    """One row per agent: h_i scaled to 0.8 of a row, filled where avoidance is active."""
    t, h = r.t[ti], r.h[ti[:, None], ai]
    fig, ax = plt.subplots(figsize=(9, 1.0 + 0.35 * ai.size + 1.0))
    for k in range(ai.size):
        base = ai.size - 1 - k  # the first agent on top
        ax.plot(t, base + 0.8 * h[:, k], color=cols[k], lw=1.2)
        ax.fill_between(t, base, base + 0.8 * h[:, k], color=cols[k], alpha=0.3, lw=0)
        ax.axhline(base, color="0.8", lw=0.5)
    _mark_tf(ax, _tf(cfg), t[-1])
    ax.set_yticks(np.arange(ai.size)[::-1], labels)
    ax.set(xlabel="t (s)", ylabel="agent (row height = h: 0 off, 1 avoiding)",
           xlim=(t[0], t[-1]), ylim=(-0.2, ai.size))
    ax.set_title(_title(r, cfg, "Avoidance transition h(t) ∈ [0, 1]", ai.size), fontsize=10)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _fig_mission(path, r, cfg, plan, ai, cols, labels, tol: float) -> None:
    """A mission, step by step: one top view per step (each agent's path during the step, its
    slots at the step's end, the reference's path), and below, over the whole run, each step's
    formation error (the step's offsets) and slot error (the largest ‖q_vi − c(t)‖) with the
    steps shaded and named."""
    steps = [st for st in plan.steps if st.kind != "land"]
    n = len(steps)
    fig = plt.figure(figsize=(max(9.0, 3.2 * n), 6.0))
    grid = fig.add_gridspec(2, n, height_ratios=[1.25, 1.0])
    lo, hi = _limits(r.q[:, ai], cfg, grow_m=cfg.control.security_distance_m)
    for k, st in enumerate(steps):
        ax = fig.add_subplot(grid[0, k])
        for ob in cfg.obstacles:
            _draw_obstacle_top(ax, ob, cfg.control.security_distance_m)
        win = (r.t >= st.t0_s) & (r.t <= st.t1_s)
        for j, a in enumerate(ai):
            ax.plot(r.q[win, a, 0], r.q[win, a, 1], color=cols[j], lw=1.1)
        slots = st.end_point[None] - st.offsets
        ax.plot(slots[ai, 0], slots[ai, 1], "o", mfc="none", mec="k", ms=6, label="slots")
        ts = np.linspace(st.t0_s, st.t1_s, 50)
        ref = np.array([plan.reference(float(x), plan.steps.index(st))[0] for x in ts])
        ax.plot(ref[:, 0], ref[:, 1], color="0.3", ls=":", lw=1.2, label="reference")
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xlabel="x (m)")
        if k == 0:
            ax.set_ylabel("y (m)")
            ax.legend(fontsize=7, loc="best")
        ax.set_title(f"{st.index + 1}. {st.kind} ({st.t0_s:.0f}–{st.t1_s:.0f} s)", fontsize=9)
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[1, :])
    k_of = np.array([plan.index_at(float(x)) for x in r.t])
    offs = np.stack([st.offsets for st in plan.steps])[k_of]
    qv = r.q + offs
    if r.lost_at_s:  # the agents never lost (a lost one's vehicle lands off its slot)
        keep = np.array([int(i) not in r.lost_at_s for i in r.ids])
        qv = qv[:, keep] if keep.any() else qv
    ref = np.array([plan.reference(float(x))[0] for x in r.t])
    err = formation_error(qv)
    slot = np.linalg.norm(qv - ref[:, None], axis=2).max(axis=1)
    floor = 1e-4
    ax.semilogy(r.t, np.maximum(err, floor), color="C0", lw=1.3,
                label="formation error (the step's offsets)")
    ax.semilogy(r.t, np.maximum(slot, floor), color="C1", lw=1.1,
                label=r"slot error $\max_i \|q_{v_i} - c(t)\|$")
    ax.axhline(tol, color="C3", ls="--", lw=1.0, label=f"tolerance {tol:g} m")
    for k, st in enumerate(steps):
        ax.axvspan(st.t0_s, st.t1_s, color=f"C{k % 10}", alpha=0.08, lw=0)
        ax.text(0.5 * (st.t0_s + st.t1_s), 0.98, st.kind, transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=8)
    ax.set(xlabel="t (s)", ylabel="m", xlim=(r.t[0], r.t[-1]))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    fig.suptitle(_title(r, cfg, "Mission, step by step", ai.size), fontsize=10)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def write_figures(result: SimResult, cfg: FleetConfig, out_dir: Path, *,
                  tolerance_m: float | None = None) -> list[Path]:
    """Write the six PNGs of `result` (simulated from `cfg`) into `out_dir`, and for a mission
    `mission_steps.png`; return their paths.

    `tolerance_m` (m) is the formation-error line; default ``cfg.simulation.tolerance_m``.
    Agent i is labelled ``A<id>`` from ``result.ids`` and keeps its colour in every figure.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tol = cfg.simulation.tolerance_m if tolerance_m is None else float(tolerance_m)
    ai, ti = _agent_indices(result.ids.size), _sample_indices(result.t.size)
    cols = _colours(ai.size)
    labels = [f"A{int(result.ids[i])}" for i in ai]
    common = (result, cfg, ai, ti, cols, labels)
    paths = {name: out_dir / f"{name}.png" for name in FIGURES}
    _fig_3d(paths["trajectories_3d"], *common)
    _fig_top(paths["trajectories_top"], *common)
    _fig_per_axis(paths["virtual_agents"], *common, which="q_v")
    _fig_per_axis(paths["velocities"], *common, which="u")
    _fig_error(paths["formation_error"], result, cfg, ti, tol)
    _fig_transition(paths["transition"], *common)
    from agents.assemble import mission_plan

    plan = mission_plan(cfg)
    if plan is not None:  # DIR/mission_steps.png
        paths["mission_steps"] = out_dir / "mission_steps.png"
        _fig_mission(paths["mission_steps"], result, cfg, plan, ai, cols, labels, tol)
    return list(paths.values())


def closest_approach_figure(studies: dict[str, dict], cfg: FleetConfig, path: Path) -> Path:
    """Monte-Carlo studies side by side (montecarlo.json contents, named by scheme): per run,
    the closest approach of two agents and of an agent to an obstacle's surface, as
    cumulative distributions, with the contact lines (two bodies; one body)."""
    radius = max(a.body_radius_m for a in cfg.agents)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
    for ax, key, contact, what in (
            (axes[0], "min_agent_distance_m", 2 * radius, "closest two agents (centres, m)"),
            (axes[1], "min_obstacle_clearance_m", radius, "closest agent to an obstacle (m)")):
        for name, mc in studies.items():
            vals = np.sort([r[key] for r in mc["per_run"] if r[key] is not None])
            if vals.size:
                ax.step(vals, np.arange(1, vals.size + 1) / vals.size, where="post",
                        label=f"{name}: {int(np.sum(vals < contact))} of {vals.size} in contact")
        ax.axvline(contact, color="red", lw=1, ls="--")
        ax.set(xlabel=what, ylabel="fraction of runs", ylim=(0, 1.02))
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3)
    first = next(iter(studies.values()))
    fig.suptitle(f"{cfg.fleet.name}: closest approach per run, {first['runs']} runs "
                 f"({first['dynamics']} dynamics{', noise' if first['noise'] else ''}); "
                 f"red: contact", fontsize=10)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
