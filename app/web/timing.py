"""A student's timing beside its demonstrators', laid out as bar charts for the staff pages.

A `train_student` or `train_gail` job stores, with the policy it registers, the histograms of
the student's rollouts and of its training demos on shared bins (`app.tasks.in_time`, under
`metrics["timing_histograms"]`). `timing_view(policy)` reads them, and only them (the web process
computes no statistic and imports no torch), and lays each statistic out as one SVG chart: per
bin a policy bar beside a demonstrators' bar, each the share of its side's values in that bin,
on one height scale for both (the sides hold different numbers of values: a jittering policy
has many more holds), a dashed line at each side's median, the bin edges in the statistic's
unit. The watch page (`/console/policies/{id}`) and the recordings page filtered to a policy's
episodes (`/recordings?policy=ID`) draw it with `_timing.html`.
"""

from __future__ import annotations

from typing import Any

from app.models import Policy
from app.tasks.in_time import TIMING_KEY

SIDES = {"policy": "Policy", "demonstrators": "Demonstrators"}
TITLES = {
    "hold_s": "Hold",
    "reaction_s": "Reaction",
    "action_changes_per_s": "Action changes per second",
    "steering_rate": "Steering rate",
}
CHART_W, CHART_H = 380, 170
LEFT, RIGHT, TOP, BOTTOM = 44, 10, 10, 34
PLOT_W, PLOT_H = CHART_W - LEFT - RIGHT, CHART_H - TOP - BOTTOM
BAR_GAP = 1.0
"""Pixels between the bins' bar pairs."""


def _number(value: Any) -> str:
    return "–" if not isinstance(value, int | float) else f"{value:.3g}"


def _chart(name: str, entry: dict[str, Any]) -> dict[str, Any]:
    """One stored statistic laid out: its captions, and the bars, median lines and ticks in
    the SVG's coordinates (none of them when neither side had a value)."""
    edges = [float(edge) for edge in entry["edges"]]
    unit = str(entry["unit"])
    sides = {
        key: {
            "key": key,
            "label": label,
            "median": entry[key]["median"],
            "median_text": _number(entry[key]["median"]),
            "total": entry[key]["values"],
            "episodes": entry[key]["episodes"],
            "counts": [int(count) for count in entry[key]["counts"]],
        }
        for key, label in SIDES.items()
    }
    chart: dict[str, Any] = {
        "name": name,
        "title": TITLES.get(name, name),
        "description": entry["description"],
        "unit": unit,
        "width": CHART_W,
        "height": CHART_H,
        "plot": {"left": LEFT, "top": TOP, "width": PLOT_W, "height": PLOT_H},
        "base": TOP + PLOT_H,
        "sides": list(sides.values()),
        "bars": [],
        "medians": [],
        "ticks": [],
    }
    if len(edges) < 2:
        return chart
    shares = {
        key: [count / max(1, sum(side["counts"])) for count in side["counts"]]
        for key, side in sides.items()
    }
    top_share = max(max(values, default=0.0) for values in shares.values()) or 1.0
    bin_w = PLOT_W / (len(edges) - 1)
    bar_w = max(0.5, (bin_w - BAR_GAP) / 2)
    for index in range(len(edges) - 1):
        for offset, key in enumerate(SIDES):
            height = round(PLOT_H * shares[key][index] / top_share, 2)
            chart["bars"].append(
                {
                    "side": key,
                    "label": SIDES[key],
                    "bin": index,
                    "count": sides[key]["counts"][index],
                    "x": round(LEFT + index * bin_w + BAR_GAP / 2 + offset * bar_w, 2),
                    "y": round(TOP + PLOT_H - height, 2),
                    "width": round(bar_w, 2),
                    "height": height,
                }
            )
    span = edges[-1] - edges[0]
    for key, side in sides.items():
        median = side["median"]
        if isinstance(median, int | float):
            fraction = min(1.0, max(0.0, (median - edges[0]) / span)) if span > 0 else 0.0
            chart["medians"].append({"side": key, "x": round(LEFT + fraction * PLOT_W, 2)})
    chart["ticks"] = [
        {"x": LEFT, "label": f"{edges[0]:.3g}", "anchor": "start"},
        {"x": LEFT + PLOT_W / 2, "label": f"{(edges[0] + edges[-1]) / 2:.3g}", "anchor": "middle"},
        {"x": LEFT + PLOT_W, "label": f"≥ {edges[-2]:.3g} {unit}", "anchor": "end"},
    ]
    chart["top_share"] = f"{top_share:.0%}"
    return chart


def timing_view(policy: Policy | None) -> dict[str, Any]:
    """The charts of `policy`'s stored timing, `{"charts": [...], "episodes", "seed"}`, or
    `{"charts": [], "reason": ...}` saying why there are none."""
    if policy is None:
        return {"charts": [], "reason": "There is no such policy."}
    stored = (policy.metrics or {}).get(TIMING_KEY)
    if not isinstance(stored, dict):
        if not (policy.params or {}).get("demo_episode_ids"):
            reason = (
                f"Policy #{policy.id} learnt from no human demonstrations (a teacher learns from "
                "rewards): there is no demonstrator to compare its timing with."
            )
        else:
            reason = (
                f"Policy #{policy.id} has no stored timing: it was trained before training jobs "
                "stored it, or with timing_episodes = 0. Train it again to see it here."
            )
        return {"charts": [], "reason": reason}
    statistics = stored.get("statistics") or {}
    return {
        "charts": [_chart(name, entry) for name, entry in statistics.items()],
        "episodes": stored.get("episodes"),
        "seed": stored.get("seed"),
    }
