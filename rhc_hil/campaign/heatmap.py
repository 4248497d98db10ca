"""A campaign's figure: a metric's median per cell over two swept fields, one panel for each
combination of the other swept fields. A grid is drawn as a heatmap; seeded draws, which
fall on no grid, as coloured points.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

from .plan import CampaignError

MAX_PANELS = 16


def _key(value: Any) -> Any:
    """A value that sorts with its kind (numbers as numbers, the rest as text)."""
    return (0, value, "") if isinstance(value, int | float) else (1, 0, str(value))


def axes_of(cells: list[dict[str, Any]], swept: tuple[str, ...], x: str | None, y: str | None) -> tuple[str, str]:
    """The two fields to draw against: those asked for, or the first two swept that vary
    (numeric ones first)."""
    varying = [k for k in swept if len({json.dumps(c[k]) for c in cells}) > 1]
    # numbers across and up, the fields of text (a mode, a path) as panels
    varying.sort(key=lambda k: not all(isinstance(c[k], int | float) for c in cells))
    for name, asked in (("--x", x), ("--y", y)):
        if asked is not None and asked not in swept:
            raise CampaignError(f"{name} {asked}: not a swept field (swept: {', '.join(swept) or 'none'})")
    rest = [k for k in varying if k not in (x, y)]
    x = x or (rest.pop(0) if rest else None)
    y = y or (rest.pop(0) if rest else None)
    if x is None or y is None or x == y:
        raise CampaignError("a heatmap needs two different swept fields that vary; this campaign has "
                            f"{len(varying)} ({', '.join(varying) or 'none'})")
    return x, y


def draw(out: Path, cells: list[dict[str, Any]], swept: tuple[str, ...], metric: str,
         x: str | None = None, y: str | None = None) -> Path:
    """Draw `metric`'s median (summary.csv's cells) over (x, y); the PNG's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    x, y = axes_of(cells, swept, x, y)
    others = [k for k in swept if k not in (x, y) and len({json.dumps(c[k]) for c in cells}) > 1]
    panels = sorted({tuple(json.dumps(c[k]) for k in others) for c in cells})
    if len(panels) > MAX_PANELS:
        raise CampaignError(f"{len(panels)} panels (one per value of {', '.join(others)}): choose the fields "
                            f"with --x and --y, at most {MAX_PANELS} panels")
    column = f"{metric}_median"
    values = [c[column] for c in cells if c.get(column) is not None and math.isfinite(c[column])]
    positive = [v for v in values if v > 0]
    norm = (LogNorm(min(positive), max(positive)) if positive and len(positive) == len(values)
            and max(positive) > 10 * min(positive) else Normalize(min(values, default=0), max(values, default=1)))
    columns = min(len(panels), 4)
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.6 * rows), squeeze=False,
                             constrained_layout=True)
    image = None
    for ax, panel in itertools.zip_longest(axes.flat, panels):
        if panel is None:
            ax.set_visible(False)
            continue
        members = [c for c in cells if tuple(json.dumps(c[k]) for k in others) == panel]
        xs = sorted({c[x] for c in members}, key=_key)
        ys = sorted({c[y] for c in members}, key=_key)
        grid: dict[tuple, float] = {}
        for c in members:
            grid[(json.dumps(c[x]), json.dumps(c[y]))] = c.get(column)
        if len(grid) == len(members) == len(xs) * len(ys):  # one cell per point of a full grid
            z = [[_number(grid[(json.dumps(vx), json.dumps(vy))]) for vx in xs] for vy in ys]
            image = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis", norm=norm)
            ax.set_xticks(range(len(xs)), [_label(v) for v in xs], rotation=90 if len(xs) > 6 else 0, fontsize=7)
            ax.set_yticks(range(len(ys)), [_label(v) for v in ys], fontsize=7)
            if len(xs) * len(ys) <= 150:
                for i, vy in enumerate(ys):
                    for j, vx in enumerate(xs):
                        value = grid[(json.dumps(vx), json.dumps(vy))]
                        bright = value is not None and math.isfinite(value) and norm(value) > 0.6
                        ax.text(j, i, "-" if value is None else f"{value:.3g}", ha="center", va="center",
                                fontsize=6, color="black" if bright else "white")
        else:  # seeded draws: each cell where it fell
            points = [(c[x], c[y], c.get(column)) for c in members]
            image = ax.scatter([p[0] for p in points], [p[1] for p in points],
                               c=[_number(p[2]) for p in points], cmap="viridis", norm=norm, s=18)
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(", ".join(f"{k}={json.loads(v)}" for k, v in zip(others, panel, strict=True)) or metric,
                     fontsize=9)
    if image is not None:
        fig.colorbar(image, ax=axes, shrink=0.8, label=f"{metric}, median over the repeats")
    path = out / f"heatmap-{metric}-{x}-{y}.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _number(value: Any) -> float:
    return float(value) if value is not None and math.isfinite(value) else math.nan


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)
