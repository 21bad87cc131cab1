"""Pictures of a closed-loop rollout (matplotlib, Agg): a BEV strip a person can watch, and the failure moment.

Each panel is the bird's-eye view at one instant in the ego frame (forward up, left to the left, metres, the
rear axle at the origin): the road around the ego (carriageways and shoulders of the route, junction boxes
and side arms, the centre line, stop lines coloured by their signal's state, crosswalks), construction
barriers, the other road users (moving vehicles, parked cars, pedestrians), the ego, the path it drove over
the last 5 s, its current plan, and the expert's drive from the same instant on the same scenario (where
given). Every colour is in the legend; the axes are in metres with a 10 m scale bar.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from mindvla_jax import geometry
from mindvla_jax.data.synthetic.objects import Furniture
from mindvla_jax.data.synthetic.planner import EGO_FRONT, EGO_LENGTH, EGO_WIDTH
from mindvla_jax.data.synthetic.rating import barrier_boxes
from mindvla_jax.data.synthetic.road import ARM_LENGTH, LANE_WIDTH, SHOULDER, arms

VIEW = (-30.0, 30.0, -20.0, 60.0)      # lateral left/right, back/forward (m)
C = {"asphalt": "#8c8c8c", "shoulder": "#c8c8c8", "centre": "#e6c619", "vehicle": "#2f6fd6", "parked": "#5c6e7e",
     "pedestrian": "#ff8c00", "barrier": "#ff5a00", "ego": "#111111", "driven": "#111111", "plan": "#d000c8",
     "expert": "#19a319", "crosswalk": "#ffffff"}
LIGHT = {0: "#22cc44", 1: "#ffc400", 2: "#ff2020"}


def _to_ego(pts, pose):
    ego = geometry.apply_inverse(np.asarray(pose, np.float64), np.asarray(pts, np.float64).reshape(-1, 2))
    return np.stack([-ego[:, 1], ego[:, 0]], -1)   # plot x = right, plot y = forward


def _box(cx, cy, yaw, half_l, half_w):
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    c = np.array([cx, cy])
    return np.stack([c + a * half_l * u + b * half_w * v for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def draw_panel(ax, r, k: int, expert=None, title: str | None = None) -> None:
    """One BEV panel of rollout ``r`` at log step ``k`` (module docstring); ``expert``: the expert's rollout
    of the same scenario (its next 5 s are drawn)."""
    from matplotlib.patches import Polygon

    world, log = r.scenario.world, r.log
    pose = tuple(log.ego[k, :3])
    t = k * log.dt
    hw = world.half_width
    route = world.route
    s0 = float(log.ego[k, 5])
    s = np.arange(max(0.0, s0 - 40.0), min(route.length, s0 + 90.0), 1.0)
    if len(s) > 1:
        for half, key in ((hw + SHOULDER, "shoulder"), (hw, "asphalt")):
            left = route.point(s, -LANE_WIDTH / 2 - half)
            right = route.point(s, -LANE_WIDTH / 2 + half)
            ax.add_patch(Polygon(_to_ego(np.concatenate([left, right[::-1]]), pose), closed=True,
                                 fc=C[key], ec="none", zorder=1))
        centre = _to_ego(route.point(s, -LANE_WIDTH / 2), pose)
        ax.plot(centre[:, 0], centre[:, 1], color=C["centre"], lw=1.2, zorder=2)
    for idx, start, h in arms(world):
        u, n = np.array([math.cos(h), math.sin(h)]), np.array([-math.sin(h), math.cos(h)])
        quad = [start + hw * n, start + ARM_LENGTH * u + hw * n, start + ARM_LENGTH * u - hw * n, start - hw * n]
        ax.add_patch(Polygon(_to_ego(quad, pose), closed=True, fc=C["asphalt"], ec="none", zorder=1))
    for it in world.intersections:
        sq = _box(it.centre[0], it.centre[1], it.heading_in, it.half_size, it.half_size)
        ax.add_patch(Polygon(_to_ego(sq, pose), closed=True, fc=C["asphalt"], ec="none", zorder=1))
        if it.light is not None:
            line = route.point(np.array([it.s_stop, it.s_stop]), np.array([-LANE_WIDTH / 2, -LANE_WIDTH / 2 + hw]))
            q = _to_ego(line, pose)
            ax.plot(q[:, 0], q[:, 1], color=LIGHT[it.light.state(t)], lw=3, zorder=3, solid_capstyle="butt")
    for cw in world.crosswalks:
        quad = [route.point(cw.s + a, -LANE_WIDTH / 2 + b) for a, b in ((-1.5, -hw), (1.5, -hw), (1.5, hw), (-1.5, hw))]
        ax.add_patch(Polygon(_to_ego(np.array(quad), pose), closed=True, fc="none", ec=C["crosswalk"], hatch="///",
                             lw=0.8, zorder=2))
    bars = barrier_boxes(Furniture(world).base)
    for b in range(len(bars.kind)):
        ax.add_patch(Polygon(_to_ego(_box(*bars.centre[b, :2], bars.yaw[b], *bars.half[b, :2]), pose), closed=True,
                             fc=C["barrier"], ec="none", zorder=4))
    for j in np.nonzero(log.veh[k, :, 5] > 0.5)[0]:
        v = log.veh[k, j]
        key = "parked" if int(log.veh_kind[j]) == 3 else "vehicle"
        ax.add_patch(Polygon(_to_ego(_box(v[0], v[1], v[2], log.veh_size[j, 0] / 2, log.veh_size[j, 1] / 2), pose),
                             closed=True, fc=C[key], ec="k", lw=0.4, zorder=5))
    if log.ped.shape[1]:
        p = _to_ego(log.ped[k, :, :2], pose)
        ax.scatter(p[:, 0], p[:, 1], s=14, c=C["pedestrian"], edgecolors="k", linewidths=0.4, zorder=6)
    lo = max(r.k0, k - 100)
    driven = _to_ego(log.ego[lo:k + 1, :2], pose)
    ax.plot(driven[:, 0], driven[:, 1], color=C["driven"], lw=1.5, zorder=7)
    if expert is not None:
        ke = min(k + 100, expert.k_end)
        q = _to_ego(expert.log.ego[k:ke + 1, :2], pose)
        ax.plot(q[:, 0], q[:, 1], color=C["expert"], lw=1.5, ls="--", zorder=7)
    plan_k = max((kk for kk in r.plans if kk <= k), default=None)
    if plan_k is not None:
        q = _to_ego(r.plans[plan_k], pose)
        ax.plot(q[:, 0], q[:, 1], color=C["plan"], lw=1.2, marker=".", ms=3, zorder=8)
    c = EGO_FRONT - EGO_LENGTH / 2
    ego = _box(pose[0] + c * math.cos(pose[2]), pose[1] + c * math.sin(pose[2]), pose[2], EGO_LENGTH / 2, EGO_WIDTH / 2)
    ax.add_patch(Polygon(_to_ego(ego, pose), closed=True, fc="white", ec=C["ego"], lw=1.5, zorder=9))
    x0, x1, y0, y1 = VIEW
    ax.plot([x1 - 14, x1 - 4], [y0 + 4, y0 + 4], color="k", lw=3, zorder=10)
    ax.text(x1 - 9, y0 + 5.5, "10 m", ha="center", fontsize=7, zorder=10)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_facecolor("#e9f2df")
    ax.set_xlabel("right of ego (m)", fontsize=7)
    ax.set_ylabel("ahead of ego (m)", fontsize=7)
    ax.tick_params(labelsize=6)
    ax.set_title(title or f"t = {t - r.k0 * log.dt:.1f} s, v = {log.ego[k, 3]:.1f} m/s", fontsize=8)


def _legend_handles(with_expert: bool):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    h = [Patch(fc=C["asphalt"], label="carriageway / box"), Patch(fc=C["shoulder"], label="shoulder"),
         Line2D([], [], color=C["centre"], label="centre line"),
         Line2D([], [], color=LIGHT[0], lw=3, label="stop line, green"),
         Line2D([], [], color=LIGHT[1], lw=3, label="stop line, yellow"),
         Line2D([], [], color=LIGHT[2], lw=3, label="stop line, red"),
         Patch(fc="none", ec="#777777", hatch="///", label="crosswalk"),
         Patch(fc=C["barrier"], label="construction barrier"), Patch(fc=C["vehicle"], ec="k", label="vehicle"),
         Patch(fc=C["parked"], ec="k", label="parked car"),
         Line2D([], [], ls="none", marker="o", mfc=C["pedestrian"], mec="k", label="pedestrian"),
         Patch(fc="white", ec=C["ego"], label="ego"), Line2D([], [], color=C["driven"], label="ego, last 5 s"),
         Line2D([], [], color=C["plan"], marker=".", label="current plan")]
    if with_expert:
        h.append(Line2D([], [], color=C["expert"], ls="--", label="expert, next 5 s"))
    h.append(Patch(fc="#e9f2df", label="off road"))
    return h


def _figure(n: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, n, figsize=(2.6 * n + 2.2, 4.0), squeeze=False)
    return plt, fig, axes[0]


def save_strip(r, out_dir, expert=None, every_s: float = 1.0, max_panels: int = 6) -> dict:
    """``strip_<scenario>_<policy>.png`` (up to ``max_panels`` panels, evenly spaced over the rollout) and
    ``rollout_<scenario>_<policy>.gif`` (a frame every ``every_s``) in ``out_dir``. Returns their paths."""
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = f"{r.spec.name}_{_slug(r.policy)}"
    ks = list(range(r.k0, r.k_end + 1, max(1, int(round(every_s / r.log.dt)))))
    picks = [ks[int(i)] for i in np.linspace(0, len(ks) - 1, min(max_panels, len(ks)))]
    plt, fig, axes = _figure(len(picks))
    for ax, k in zip(axes, picks):
        draw_panel(ax, r, k, expert)
    fig.suptitle(f"closed loop: {r.policy} on {r.spec.name} ({r.spec.cluster}), replanning every "
                 f"{r.replan * 0.1:.1f} s", fontsize=9)
    fig.legend(handles=_legend_handles(expert is not None), loc="center right", fontsize=6, frameon=False)
    fig.subplots_adjust(left=0.05, right=0.84, wspace=0.35, top=0.85, bottom=0.12)
    png = out / f"strip_{tag}.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    frames = []
    for k in ks:
        plt, fig, axes = _figure(1)
        draw_panel(axes[0], r, k, expert, title=f"{r.policy} on {r.spec.name}: t = {(k - r.k0) * r.log.dt:.1f} s, "
                                                f"v = {r.log.ego[k, 3]:.1f} m/s")
        fig.legend(handles=_legend_handles(expert is not None), loc="center right", fontsize=6, frameon=False)
        fig.subplots_adjust(left=0.12, right=0.55, top=0.9, bottom=0.12)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        frames.append(Image.open(io.BytesIO(buf.getvalue())).convert("P", palette=Image.Palette.ADAPTIVE))
    gif = out / f"rollout_{tag}.gif"
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=int(every_s * 1000), loop=0)
    return {"strip": str(png), "gif": str(gif)}


def save_failure(r, metrics: dict, out_dir, expert=None) -> str | None:
    """``failure_<scenario>_<policy>.png``: the first collision or violation of ``metrics["events"]``, at
    that instant and 1 s before; None if the rollout has none."""
    bad = [e for e in metrics["events"] if e["kind"] != "speeding"] or metrics["events"]
    if not bad:
        return None
    ev = bad[0]
    k = int(ev["step"])
    plt, fig, axes = _figure(2)
    draw_panel(axes[0], r, max(r.k0, k - 10), expert)
    draw_panel(axes[1], r, k, expert, title=f"t = {ev['t']:.1f} s: {ev['kind'].replace('_', ' ')} ({ev['what']})")
    fig.suptitle(f"first failure: {r.policy} on {r.spec.name} ({r.spec.cluster})", fontsize=9)
    fig.legend(handles=_legend_handles(expert is not None), loc="center right", fontsize=6, frameon=False)
    fig.subplots_adjust(left=0.08, right=0.72, wspace=0.35, top=0.85, bottom=0.12)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"failure_{r.spec.name}_{_slug(r.policy)}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).strip("_").lower()
