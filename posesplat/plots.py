"""PNG plots of camera errors (matplotlib, Agg, no display needed).

The figures are built with ``matplotlib.figure.Figure`` and the Agg canvas directly: pyplot is not
imported, so no GUI backend is touched and the global backend of a notebook or an application that
imports this module is left alone. Every function writes its PNG atomically (a temporary file beside
it, then renamed) and returns the path.

- :func:`plot_pose_errors`: per-image rotation and translation errors of one
  :func:`posesplat.metrics.pose_errors` result, or of two side by side (before / after);
  ``refine-cameras eval --plot`` uses it.
- :func:`plot_before_after`: the same per-image bars for several experiment cells, one row each.
- :func:`plot_errors_vs_noise`: an experiment's errors against its noise levels, one line per
  variant (median over seeds, min..max bars), with the input (before) errors dashed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from .atomic import atomic_file

__all__ = ["METRICS", "plot_pose_errors", "plot_before_after", "plot_errors_vs_noise"]

#: (key in pose_errors, axis label) of the four error kinds.
METRICS = (
    ("rotation_deg", "rotation error (deg)"),
    ("translation_rel", "translation error (x scene size)"),
    ("focal_pct", "focal error (%)"),
    ("pp_px", "principal point error (px)"),
)

_BEFORE, _AFTER = "#d62728", "#1f77b4"  # red: input cameras, blue: refined
_MAX_NAMED = 40  # more images than this: index the x axis instead of naming each image


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as f:
        fig.savefig(f, format="png", dpi=110)
    return path


def _per_image_bars(ax_rot, ax_trans, errors: Sequence[Mapping], labels: Sequence[str],
                    colors: Sequence[str]) -> None:
    """Grouped per-image bars of rotation (ax_rot) and translation (ax_trans) errors."""
    names = sorted(set().union(*(e["per_image"] for e in errors)))
    x = np.arange(len(names))
    width = 0.8 / len(errors)
    for ax, key, unit in ((ax_rot, "rotation_deg", "deg"), (ax_trans, "translation_rel", "x scene size")):
        for k, (err, label, color) in enumerate(zip(errors, labels, colors)):
            vals = [err["per_image"].get(n, {}).get(key, math.nan) for n in names]
            med = err[key]["median"]
            ax.bar(x + (k - (len(errors) - 1) / 2) * width, vals, width, color=color,
                   label=f"{label} (median {med:.3g})")
        ax.set_ylabel(f"{key.split('_')[0]} error ({unit})")
        ax.margins(y=0.2)  # room for the legend
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(axis="y", alpha=0.3)
        ax.set_xlim(-0.6, len(names) - 0.4)
        if len(names) <= _MAX_NAMED:
            ax.set_xticks(x, names, rotation=90, fontsize=6)
        else:
            ax.set_xlabel(f"image (by name, {len(names)})")


def plot_pose_errors(errors: Mapping, path, *, before: Optional[Mapping] = None,
                     title: Optional[str] = None, labels: Sequence[str] = ("before", "after")) -> Path:
    """Per-image rotation and translation error bars of a ``pose_errors`` result.

    With ``before`` (another ``pose_errors`` result against the same reference, e.g. of the input
    model) the two are drawn side by side per image: ``before`` red, ``errors`` blue, labelled
    ``labels``. Writes a PNG to ``path`` and returns it.
    """
    errs = [errors] if before is None else [before, errors]
    labs = ["errors"] if before is None else list(labels)
    cols = [_AFTER] if before is None else [_BEFORE, _AFTER]
    n = len(set().union(*(e["per_image"] for e in errs)))
    fig = _figure(max(6.0, min(24.0, 2.5 + 0.18 * n * len(errs))), 6.0)
    ax_rot, ax_trans = fig.subplots(2, 1, sharex=True)
    _per_image_bars(ax_rot, ax_trans, errs, labs, cols)
    if len(errs[-1]["per_image"]) <= _MAX_NAMED:
        ax_rot.tick_params(labelbottom=False)
    def med(k):
        return " -> ".join(f"{e[k]['median']:.3g}" for e in errs)

    sub = (f"{errs[-1]['num_images']} images; focal {med('focal_pct')} %, "
           f"principal point {med('pp_px')} px (median{', ' + ' -> '.join(labs) if len(errs) > 1 else ''})")
    fig.suptitle(f"{title}\n{sub}" if title else sub, fontsize=9)
    return _save(fig, path)


def plot_before_after(cells: Sequence[tuple[str, Mapping, Mapping]], path, *, max_cells: int = 12) -> Path:
    """Per-image errors before and after refinement for each cell: one row per cell of
    ``(title, before_errors, after_errors)`` (``pose_errors`` results), rotation left and
    translation right. At most ``max_cells`` rows (the first ones); the title says how many were
    left out."""
    if not cells:
        raise ValueError("plot_before_after: no cells")
    shown = list(cells)[:max_cells]
    n = max(len(set(b["per_image"]) | set(a["per_image"])) for _, b, a in shown)
    fig = _figure(max(9.0, min(26.0, 3.0 + 0.3 * n)), 0.4 + 2.6 * len(shown))
    axes = np.atleast_2d(fig.subplots(len(shown), 2, squeeze=False))
    for row, (title, b, a) in zip(axes, shown):
        _per_image_bars(row[0], row[1], [b, a], ["before", "after"], [_BEFORE, _AFTER])
        row[0].set_title(title, fontsize=8, loc="left")
    head = "per-image camera errors, input (before) and refined (after)"
    if len(cells) > len(shown):
        head += f"; first {len(shown)} of {len(cells)} cells"
    fig.suptitle(head, fontsize=10)
    return _save(fig, path)


_LEVEL_KEYS = ("rot_deg", "trans", "focal", "pp", "points")


def _level(row: Mapping) -> tuple:
    """A result row's noise level (rows written before ``noise_points`` existed kept the points)."""
    return (row["noise_rot_deg"], row["noise_trans"], row["noise_focal"], row["noise_pp"],
            row.get("noise_points", "keep"))


def _noise_axis(levels: Sequence[Mapping]) -> tuple[list[float], list[str], str, bool]:
    """x positions, tick labels, axis label and whether the axis is numeric for noise levels."""
    varying = [k for k in _LEVEL_KEYS if len({lv[k] for lv in levels}) > 1]
    if len(varying) == 1 and varying[0] != "points":
        k = varying[0]
        xs = [float(lv[k]) for lv in levels]
        return xs, [f"{x:g}" for x in xs], f"noise {k}", True
    xs = list(range(len(levels)))
    ticks = ["\n".join([f"{k} {lv[k]:g}" for k in _LEVEL_KEYS[:4] if lv[k]]
                       + ([f"points {lv['points']}"] if lv["points"] != "keep" else [])) or "none"
             for lv in levels]
    return [float(x) for x in xs], ticks, "noise level", False


def plot_errors_vs_noise(rows: Sequence[Mapping], path, *, metrics=METRICS) -> Path:
    """Errors against noise level per variant, one figure row per scene, one column per metric.

    ``rows`` are experiment result rows (see ``posesplat.experiment``): each needs ``scene``,
    ``variant``, ``seed``, ``noise_rot_deg``, ``noise_trans``, ``noise_focal``, ``noise_pp`` (and
    ``noise_points``, "keep" where absent) and,
    for each metric key ``m``, ``before_m_median`` and ``after_m_median``. Plotted: the median over
    seeds of the per-cell median, with bars from the smallest to the largest seed. If only one
    noise parameter varies it is the x axis; otherwise the levels are evenly spaced and labelled.
    A y axis is logarithmic where its values are all positive and span more than 20x.
    """
    if not rows:
        raise ValueError("plot_errors_vs_noise: no rows")
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    fig = _figure(4.2 * len(metrics), 3.4 * len(scenes) + 0.5)
    axes = fig.subplots(len(scenes), len(metrics), squeeze=False)
    palette = ["#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]
    for si, scene in enumerate(scenes):
        srows = [r for r in rows if r["scene"] == scene]
        levels = list(dict.fromkeys(_level(r) for r in srows))
        level_dicts = [dict(zip(_LEVEL_KEYS, lv)) for lv in levels]
        xs, ticks, xlabel, numeric = _noise_axis(level_dicts)

        def series(filter_rows, key):
            med, lo, hi = [], [], []
            for lv in levels:
                v = [float(r[key]) for r in filter_rows if _level(r) == lv]
                v = [x for x in v if math.isfinite(x)]
                med.append(float(np.median(v)) if v else math.nan)
                lo.append(min(v) if v else math.nan)
                hi.append(max(v) if v else math.nan)
            return np.array(med), np.array(lo), np.array(hi)

        for mi, (m, label) in enumerate(metrics):
            ax = axes[si][mi]
            plotted = []
            # the input errors do not depend on the variant: one dashed line from all rows
            before_rows = {(*_level(r), r["seed"]): r for r in srows}.values()
            med, lo, hi = series(list(before_rows), f"before_{m}_median")
            ax.errorbar(xs, med, yerr=[med - lo, hi - med], color="k", ls="--", marker="x", capsize=3,
                        label="before (input)")
            plotted += [med, lo]
            for vi, variant in enumerate(variants):
                vrows = [r for r in srows if r["variant"] == variant]
                if not vrows:
                    continue
                med, lo, hi = series(vrows, f"after_{m}_median")
                ax.errorbar(xs, med, yerr=[med - lo, hi - med], color=palette[vi % len(palette)], marker="o",
                            capsize=3, label=variant)
                plotted += [med, lo]
            vals = np.concatenate(plotted)
            vals = vals[np.isfinite(vals)]
            if len(vals) and (vals > 0).all() and vals.max() / vals.min() > 20:
                ax.set_yscale("log")
            else:
                top = float(vals.max()) if len(vals) else 0.0
                ax.set_ylim(0, 1.12 * top if top > 0 else 1.0)
            if numeric and len(xs) > 1 and min(xs) > 0 and max(xs) / min(xs) > 20:
                ax.set_xscale("log")
                ax.minorticks_off()
            ax.set_xticks(xs, ticks, fontsize=7)
            ax.set_xlabel(xlabel, fontsize=8)
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
            if mi == 0:
                ax.set_title(scene, fontsize=9, loc="left")
            if si == 0 and mi == len(metrics) - 1:
                ax.legend(fontsize=7)
    fig.suptitle("camera errors vs noise (median over seeds; bars: min..max)", fontsize=10)
    return _save(fig, path)
