"""The figures: CMA-ES convergence, cost over time, validation by controller.

Every function draws on the Agg backend (no display) and returns the
:class:`matplotlib.figure.Figure`; :func:`save` writes it as PNG and PDF. Artists that a
reader (or a test) looks for carry a ``gid``: ``ellipse-G<k>``, ``step-G<k>``,
``samples-g<k>``, ``mean-G<k>``, ``best``, ``bar-<condition>-<day>``,
``sig-…``; error bars are containers labelled ``_errorbar-<condition>-<day>``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.colors import Colormap, ListedColormap
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, FancyArrowPatch, Rectangle

from hilo_protocol.analysis.loading import CONDITIONS, ParticipantData

#: How each condition is named and drawn.
LABELS = {"baseline": "Baseline\n$K_{base}$", "best": "Optimised\n$K_{opt}$ (best)",
          "last_mean": "Last mean\n(CMA-ES mean)", "no_assistance": "No\nassistance"}
SHORT = {"baseline": "baseline", "best": "best", "last_mean": "last mean",
         "no_assistance": "no assistance"}
COLOURS = {"baseline": "#6b6b6b", "best": "#d62728", "last_mean": "#1f77b4",
           "no_assistance": "#c7c7c7"}
DAY_COLOURS = {1: "#9ecae1", 2: "#2b6ca3"}
ARROW = "#ffb000"


def generation_cmap(n: int) -> Colormap:
    """Purple → green colours for ``n`` distributions (no yellow: the arrows are)."""
    return ListedColormap(plt.get_cmap("viridis")(np.linspace(0.0, 0.8, max(n, 2))))


def save(fig: Figure, out: Path, stem: str) -> list[Path]:
    """Write ``<stem>.png`` (150 dpi) and ``<stem>.pdf`` to ``out``; close the figure."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.png", out / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150, bbox_inches="tight")
    fig.savefig(paths[1], bbox_inches="tight")
    plt.close(fig)
    return paths


# -- convergence ------------------------------------------------------------------------
def _ellipse(mean: np.ndarray, cov: np.ndarray, **kw: object) -> Ellipse:
    """The 1-σ ellipse (Mahalanobis distance 1) of N(mean, cov)."""
    values, vectors = np.linalg.eigh(np.asarray(cov, dtype=float))
    values = np.clip(values, 0.0, None)
    angle = float(np.degrees(np.arctan2(vectors[1, 1], vectors[0, 1])))
    return Ellipse(tuple(mean), 2 * np.sqrt(values[1]), 2 * np.sqrt(values[0]),
                   angle=angle, **kw)


View = tuple[np.ndarray, np.ndarray]


def default_view(p: ParticipantData, margin: float = 0.25) -> View:
    """The bounds widened by ``margin`` of their range on every side."""
    lo, hi = p.bounds
    return lo - margin * (hi - lo), hi + margin * (hi - lo)


def _outside(p: ParticipantData, lo: np.ndarray, hi: np.ndarray) -> int:
    pts = np.vstack([g.sampled for g in p.generations]) if p.generations else np.zeros((0, 2))
    return int(np.sum(np.any((pts < lo) | (pts > hi), axis=1)))


def draw_convergence(ax: Axes, p: ParticipantData, legend: bool = True,
                     view: View | None = None) -> None:
    """The CMA-ES mean's path G1 … G(n+1) in the hip–knee stiffness plane, the 1-σ
    ellipse of σ²C of every generation, the sampled points and the step arrows."""
    means, covs = p.mean_path()
    cmap = generation_cmap(len(means))
    lo, hi = p.bounds
    ax.add_patch(Rectangle(tuple(lo), *(hi - lo), fill=False, ls="--", lw=0.8,
                           ec="0.5", gid="bounds"))
    for k, (m, c) in enumerate(zip(means, covs, strict=True)):
        ax.add_patch(_ellipse(m, c, fill=False, lw=1.2, ec=cmap(k), gid=f"ellipse-G{k + 1}"))
    for k, g in enumerate(p.generations):
        ax.scatter(g.sampled[:, 0], g.sampled[:, 1], s=14, color=cmap(k), alpha=0.85,
                   edgecolors="none", zorder=3, gid=f"samples-g{g.number}")
    for k in range(len(means) - 1):
        ax.add_patch(FancyArrowPatch(tuple(means[k]), tuple(means[k + 1]),
                                     arrowstyle="-|>", mutation_scale=12, lw=1.6,
                                     color=ARROW, zorder=5, gid=f"step-G{k + 1}",
                                     shrinkA=0, shrinkB=0))
    ax.scatter(means[:, 0], means[:, 1], s=16, color="k", zorder=6, gid="means")
    best = p.best_trial()
    if best is not None:
        ax.scatter([best["k_hip"]], [best["k_knee"]], marker="*", s=STAR_SIZE,
                   color="#d62728", edgecolors="k", linewidths=0.6, zorder=8, gid="best")
    view_lo, view_hi = view if view is not None else default_view(p)
    ax.set_xlim(view_lo[0], view_hi[0])
    ax.set_ylim(view_lo[1], view_hi[1])
    ax.set_aspect("equal")
    day2 = _day_start(p)
    labelled = [k for k in range(len(means)) if k in (0, len(means) - 1) or k == day2]
    _label_means(ax, means, labelled, day2,
                 None if best is None else (float(best["k_hip"]), float(best["k_knee"])))
    outside = _outside(p, view_lo, view_hi)
    if outside:
        ax.text(0.98, 0.98, f"{outside} sampled point(s) outside the view",
                transform=ax.transAxes, ha="right", va="top", fontsize=7, color="0.3",
                gid="outside-note", zorder=10,
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.85))
    ax.set_xlabel("hip stiffness $K_{hip}$ (Nm/rad)")
    ax.set_ylabel("knee stiffness $K_{knee}$ (Nm/rad)")
    ax.set_title(f"{p.id}: {len(p.told)} generations")
    if legend:
        ax.figure.legend(handles=_convergence_handles(), loc="outside lower center",
                         fontsize=8, ncol=6, frameon=False)


#: Marker area of the best trial's star (points²): its radius is under 6 points.
STAR_SIZE = 140
#: Distance (points, along each axis) of a mean's label from the mean: more than the
#: star's radius plus the label's padding, so a label never reaches past the mean.
LABEL_OFFSET = 8


def _label_quadrant(mean: np.ndarray, star: tuple[float, float] | None,
                    default: tuple[int, int]) -> tuple[int, int]:
    """Where a mean's label goes, (±1, ±1) = (right/left, above/below): ``default``,
    unless the best trial's star lies that way from the mean; then the opposite side.

    The label's box lies wholly in its quadrant, beyond the star's radius, and the star
    is wholly outside it, at any zoom or aspect ratio: the sign of a direction survives
    every scaling of the axes.
    """
    if star is None:
        return default
    dx, dy = star[0] - mean[0], star[1] - mean[1]
    if (dx == 0 or np.sign(dx) == default[0]) and (dy == 0 or np.sign(dy) == default[1]):
        return -default[0], -default[1]
    return default


def _label_means(ax: Axes, means: np.ndarray, labelled: list[int], day2: int | None,
                 star: tuple[float, float] | None) -> None:
    """Label the first, the last and the first day-2 mean ``G<k+1>``, never over the star.

    G(day 2) goes below-right, the others above-left (so they do not cover each other),
    each moved to the opposite side when the best trial's star is on its side.
    """
    for k in labelled:
        default = (1, -1) if k == day2 else (-1, 1)
        sx, sy = _label_quadrant(means[k], star, default)
        ax.annotate(f"G{k + 1}", means[k], xytext=(sx * LABEL_OFFSET, sy * LABEL_OFFSET),
                    textcoords="offset points", fontsize=8, fontweight="bold", zorder=9,
                    gid=f"mean-G{k + 1}", ha="left" if sx > 0 else "right",
                    va="bottom" if sy > 0 else "top",
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))


def _day_start(p: ParticipantData) -> int | None:
    """Index in the mean path of the first mean of day 2 (the distribution of its first
    generation), or None for a one-day study."""
    for k, g in enumerate(p.generations):
        if g.day is not None and g.day > 1:
            return k
    return None


def _convergence_handles() -> list[Line2D]:
    return [
        Line2D([], [], color="k", marker="o", ls="", ms=4, label="mean $m^g$ (G1 = $m^0$)"),
        Line2D([], [], color=ARROW, lw=2, label="step $m^g \\to m^{g+1}$"),
        Line2D([], [], color="tab:purple", lw=1.2, label="1-σ ellipse of $σ^2C$"),
        Line2D([], [], color="tab:purple", marker="o", ls="", ms=4, alpha=0.8,
               label="sampled points"),
        Line2D([], [], color="#d62728", marker="*", ls="", ms=9, mec="k", label="best trial"),
        Line2D([], [], color="0.5", ls="--", lw=0.8, label="bounds"),
    ]


def _generation_colorbar(fig: Figure, axes: list[Axes], n: int) -> None:
    sm = plt.cm.ScalarMappable(cmap=generation_cmap(n), norm=plt.Normalize(0.5, n + 0.5))
    bar = fig.colorbar(sm, ax=axes, shrink=0.8, pad=0.02)
    ticks = range(1, n + 1)
    bar.set_ticks(list(ticks))
    bar.set_ticklabels([f"G{k}" for k in ticks])
    bar.set_label("generation: its 1-σ ellipse and the points sampled from it")


def draw_mean_trace(ax: Axes, p: ParticipantData) -> None:
    """The mean's hip and knee stiffness against generation, ± one σ of σ²C."""
    means, covs = p.mean_path()
    g = np.arange(1, len(means) + 1)
    for j, (name, colour) in enumerate((("hip", "#8c564b"), ("knee", "#17becf"))):
        sd = np.sqrt(covs[:, j, j])
        ax.plot(g, means[:, j], marker="o", ms=4, color=colour, label=f"mean $K_{{{name}}}$",
                gid=f"trace-{name}")
        ax.fill_between(g, means[:, j] - sd, means[:, j] + sd, color=colour, alpha=0.15,
                        lw=0, label=f"± σ ({name})")
    start = _day_start(p)
    if start is not None:
        ax.axvline(start + 0.5, color="0.4", ls=":", lw=1)
        ax.text(start + 0.6, ax.get_ylim()[1], "day 2", va="top", fontsize=8, color="0.3")
    lo, hi = p.bounds
    ax.axhspan(min(lo), max(hi), color="0.95", zorder=-1)
    ax.set_xticks(g)
    ax.set_xticklabels([f"G{k}" for k in g], fontsize=7)
    ax.set_xlabel("generation mean")
    ax.set_ylabel("stiffness (Nm/rad)")
    ax.set_title("mean ± σ per joint")
    ax.legend(fontsize=7, loc="best")


def convergence_figure(p: ParticipantData) -> Figure:
    """One participant's convergence figure: the stiffness plane, and the mean's trace."""
    fig, (ax, trace) = plt.subplots(1, 2, figsize=(11, 5.2), layout="constrained",
                                    width_ratios=[1.25, 1])
    draw_convergence(ax, p)
    _generation_colorbar(fig, [ax], len(p.told) + 1)
    draw_mean_trace(trace, p)
    return fig


def convergence_grid(participants: list[ParticipantData]) -> Figure:
    """The paper's convergence figure: every participant side by side."""
    n = len(participants)
    cols = min(3, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.4 * rows),
                             layout="constrained", squeeze=False)
    for k, (ax, p) in enumerate(zip(axes.flat, participants, strict=False)):
        draw_convergence(ax, p, legend=k == 0)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    longest = max(len(p.told) for p in participants) + 1
    _generation_colorbar(fig, list(axes.flat[:n]), longest)
    fig.suptitle("CMA-ES adaptation of the covariance and the generation mean, "
                 "all participants", fontsize=11)
    return fig


# -- cost over time ---------------------------------------------------------------------
#: Minutes left blank between two days on the time axis.
DAY_GAP_MIN = 20.0


def timeline(p: ParticipantData) -> tuple[pd.DataFrame, dict[int, tuple[float, float]], str]:
    """The trials with an ``x`` column on one axis across days (day ``d`` shifted to
    start after day ``d − 1`` plus a gap), each day's x range, and the axis label."""
    trials = p.trials.copy()
    by_time = p.timing == "recordings"
    trials["local"] = trials["t_day_min"] if by_time else trials.groupby("day").cumcount() + 1.0
    gap = DAY_GAP_MIN if by_time else 3.0
    spans: dict[int, tuple[float, float]] = {}
    offset = 0.0
    x = pd.Series(np.nan, index=trials.index)
    for day, rows in trials.groupby("day", sort=True):
        x[rows.index] = rows["local"] + offset
        end = float(rows["local"].max()) + (3.0 if by_time else 1.0)
        spans[int(day)] = (offset, offset + end)
        offset += end + gap
    trials["x"] = x
    label = ("minutes into the day's session (both days on one axis)" if by_time
             else "trial number within each day")
    return trials, spans, label


def _day_ticks(ax: Axes, spans: dict[int, tuple[float, float]], step: float) -> None:
    """Ticks that restart at 0 at the start of every day."""
    ticks, labels = [], []
    for a, b in spans.values():
        for local in np.arange(0.0, b - a + 1e-9, step):
            ticks.append(a + local)
            labels.append(f"{local:g}")
    ax.set_xticks(ticks)
    ax.set_xticklabels(labels, fontsize=8)


def draw_costs(ax: Axes, p: ParticipantData, legend: bool = True) -> None:
    """Cost of every completed trial over time, both days on one axis: optimisation
    trials coloured by generation, validation and other trials by condition."""
    trials, spans, label = timeline(p)
    for day, (a, b) in spans.items():
        ax.axvspan(a, b, color="0.96" if day % 2 else "0.91", zorder=-2)
        ax.text((a + b) / 2, 0.97, f"day {day}", transform=ax.get_xaxis_transform(),
                ha="center", va="top", fontsize=9, fontweight="bold", color="0.35")
    opt = trials[trials["phase"] == "optimisation"]
    n_gen = int(opt["generation"].max()) if len(opt) else 1
    cmap = generation_cmap(n_gen + 1)
    for gen, rows in opt.groupby("generation"):
        ax.scatter(rows["x"], rows["cost"], s=16, color=cmap(int(gen) - 1), zorder=3,
                   gid=f"cost-g{int(gen)}")
        ax.hlines(rows["cost"].median(), rows["x"].min(), rows["x"].max(), color=cmap(
            int(gen) - 1), lw=1.5, zorder=2, gid=f"median-g{int(gen)}")
    markers = {"validation": "D", "familiarisation": "s", "final": "v"}
    for phase, marker in markers.items():
        rows = trials[trials["phase"] == phase]
        for condition, group in rows.groupby("condition"):
            ax.scatter(group["x"], group["cost"], marker=marker, s=26,
                       color=COLOURS.get(str(condition), "k"), edgecolors="k",
                       linewidths=0.5, zorder=4, gid=f"cost-{phase}-{condition}")
    ax.set_xlabel(label)
    ax.set_ylabel("cost (Eq. 1)")
    ax.set_title(p.id, loc="left", fontsize=10)
    ax.set_xlim(min(a for a, _ in spans.values()) - 1, max(b for _, b in spans.values()) + 1)
    _day_ticks(ax, spans, 30.0 if p.timing == "recordings" else 10.0)
    ax.set_ylim(bottom=0)
    if legend:
        ax.figure.legend(handles=_cost_handles(), fontsize=8, loc="outside lower center",
                         ncol=4, frameon=False)


def _cost_handles() -> list[Line2D]:
    def h(marker: str, colour: str, label: str) -> Line2D:
        return Line2D([], [], marker=marker, ls="", color=colour, mec="k", mew=0.5, ms=5,
                      label=label)

    return [Line2D([], [], marker="o", ls="-", color="tab:purple", ms=4,
                   label="optimisation (colour: generation; line: median)"),
            h("s", COLOURS["baseline"], "familiarisation (baseline)"),
            *[h("D", COLOURS[c], f"validation: {SHORT[c]}") for c in CONDITIONS],
            h("v", COLOURS["no_assistance"], "final (no assistance)")]


def costs_figure(p: ParticipantData) -> Figure:
    """One participant's costs over both days."""
    fig, ax = plt.subplots(figsize=(10, 4.2), layout="constrained")
    draw_costs(ax, p)
    return fig


def costs_grid(participants: list[ParticipantData]) -> Figure:
    """Every participant's costs over time, one row each."""
    n = len(participants)
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.6 * n + 0.6), layout="constrained",
                             squeeze=False)
    for k, (ax, p) in enumerate(zip(axes[:, 0], participants, strict=True)):
        draw_costs(ax, p, legend=k == 0)
        if k < n - 1:
            ax.set_xlabel("")
    fig.suptitle("Cost of every trial over time", fontsize=11)
    return fig
