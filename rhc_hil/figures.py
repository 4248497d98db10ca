"""Figures like the paper's Figs. 6-10: path, inputs, errors and wheel torques."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _col(rows: list[dict], name: str) -> np.ndarray:
    return np.array([float(row[name]) for row in rows])


def plot_run(rows: list[dict], out_dir: Path, title: str) -> list[Path]:
    """Write path.png, inputs.png, errors.png and torques.png; return their paths."""
    t = _col(rows, "t")
    written = []

    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.plot(_col(rows, "x_ref"), _col(rows, "y_ref"), "k--", lw=1, label="reference")
    ax.plot(_col(rows, "x"), _col(rows, "y"), "C0", lw=1.5, label="robot")
    ax.plot(float(rows[0]["x"]), float(rows[0]["y"]), "C3o", label="start")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{title}: path (a)")
    ax.axis("equal")
    ax.legend(loc="best")
    written.append(_save(fig, out_dir / "path.png"))

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(t, _col(rows, "v"))
    axes[0].set(ylabel="v [m/s]", title=f"{title}: inputs (b)")
    axes[1].plot(t, _col(rows, "w"), "C1")
    axes[1].set(ylabel="w [rad/s]", xlabel="t [s]")
    written.append(_save(fig, out_dir / "inputs.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, label in (("e1", "e1 [m]"), ("e2", "e2 [m]"), ("e3", "e3 [rad]")):
        ax.plot(t, _col(rows, name), label=label)
    ax.set(xlabel="t [s]", title=f"{title}: tracking errors (c)")
    ax.legend(loc="best")
    written.append(_save(fig, out_dir / "errors.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, _col(rows, "torque_right"), label="tau_r")
    ax.plot(t, _col(rows, "torque_left"), label="tau_l")
    ax.set(xlabel="t [s]", ylabel="torque [N m]", title=f"{title}: wheel torques (d)")
    ax.legend(loc="best")
    written.append(_save(fig, out_dir / "torques.png"))
    return written


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
