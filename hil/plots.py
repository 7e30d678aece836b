"""The paper's figures 5 to 12: path, lateral error, steering angle, lateral acceleration.

One figure per quantity and speed: both controllers overlaid (robust solid, conventional
dashed), the three variants of the car coloured (nominal, light, bank). PNG, no display needed.
Every curve shows the judged window only (engaged, on the reference path; see
:func:`hil.harness.judged_mask`): the run-out past the path's end is not tracking.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from controller.law.model import G_MPS2
from hil.harness import RunData, judged_mask, truth_arrays

VARIANT_COLOURS = {"nominal": "tab:blue", "light": "tab:orange", "bank": "tab:green"}
QUANTITIES = (
    ("path", "Path", "X [m]", "Y [m]"),
    ("lateral_error", "Lateral position error", "time [s]", "e_y [m]"),
    ("steering", "Front steering angle", "time [s]", "delta [deg]"),
    ("lateral_acceleration", "Lateral acceleration", "time [s]", "a_y [m/s^2]"),
)


def judged_truth(run: RunData) -> dict[str, np.ndarray]:
    """The ground truth with every sample outside the judged window set to NaN (a gap in the
    plot), the time axis kept."""
    t = truth_arrays(run)
    judged = judged_mask(run, t)
    return {k: (v if k == "time_s" else np.where(judged, v.astype(float), np.nan))
            for k, v in t.items()}


def _variant(name: str) -> str:
    return next((v for v in VARIANT_COLOURS if name.endswith(v)), "nominal")


def paper_figures(runs: list[RunData], out_dir: Path) -> list[Path]:
    """Write figures 5-8 (60 km/h) and 9-12 (80 km/h); return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    by_speed: dict[int, list[RunData]] = {}
    for r in runs:
        by_speed.setdefault(round(r.scenario.speed_mps * 3.6), []).append(r)
    written = []
    number = 5
    for kph in sorted(by_speed):
        group = by_speed[kph]
        for key, title, xlabel, ylabel in QUANTITIES:
            fig, ax = plt.subplots(figsize=(8, 4.2), dpi=110)
            if key == "path":
                ref = group[0].scenario.path
                ax.plot(ref.x_m, ref.y_m, color="black", lw=1.0, label="reference")
            for r in group:
                t = judged_truth(r)
                colour = VARIANT_COLOURS[_variant(r.scenario.name)]
                style = "-" if r.spec.controller == "robust" else "--"
                label = f"{r.spec.label}, {_variant(r.scenario.name)}"
                x, y = {
                    "path": (t["x_m"], t["y_m"]),
                    "lateral_error": (t["time_s"], t["e_y_m"]),
                    "steering": (t["time_s"], np.degrees(t["steer_angle_rad"])),
                    "lateral_acceleration": (t["time_s"], t["lat_accel_mps2"]),
                }[key]
                ax.plot(x, y, style, color=colour, lw=1.2, label=label)
            if key == "lateral_acceleration":
                for sign in (1, -1):
                    ax.axhline(sign * 0.4 * G_MPS2, color="red", lw=0.8, ls=":")
            mu = group[0].scenario.plant.road.friction
            ax.set_title(f"Fig. {number}: {title}, {kph} km/h, mu = {mu:g}")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(ylabel)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, ncol=2)
            fig.tight_layout()
            path = out_dir / f"fig{number:02d}_{kph}kph_{key}.png"
            fig.savefig(path)
            plt.close(fig)
            written.append(path)
            number += 1
    return written


def run_figure(run: RunData, out_dir: Path) -> Path:
    """The four quantities of one run on one page, over its judged window."""
    t = judged_truth(run)
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), dpi=100)
    ref = run.scenario.path
    axes[0].plot(ref.x_m, ref.y_m, "k-", lw=0.8, label="reference")
    axes[0].plot(t["x_m"], t["y_m"], lw=1.2, label="car")
    axes[1].plot(t["time_s"], t["e_y_m"])
    axes[2].plot(t["time_s"], np.degrees(t["steer_angle_rad"]))
    axes[3].plot(t["time_s"], t["lat_accel_mps2"])
    for sign in (1, -1):
        axes[3].axhline(sign * 0.4 * G_MPS2, color="red", lw=0.8, ls=":")
    for ax, (_, title, xlabel, ylabel) in zip(axes, QUANTITIES, strict=True):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"{run.scenario.name} - {run.spec.label}")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "run.png"
    fig.savefig(path)
    plt.close(fig)
    return path
