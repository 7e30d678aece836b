"""The figures of a campaign's report.md: the distribution of each judged metric per profile and
controller, and the metric against each varied parameter (one point per run), so that where
a controller's worst runs sit in the parameter space shows at a glance.

They need matplotlib (the ``hil`` extra); without it :func:`campaign_figures` returns no
figures and the report says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign_report import DISTRIBUTED, TIME_ABOVE_BUDGET_S
from hil.campaign_spec import CampaignSpec

FIGURES = "figures"


def _label(row: dict[str, Any]) -> str:
    return f"{row['profile']} {row['controller']}"


def campaign_figures(spec: CampaignSpec, rows: list[dict[str, Any]], out: Path) -> list[Path]:
    """Write the figures into ``out/figures``; their paths (none without matplotlib or a run
    that finished)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return []
    folder = out / FIGURES
    folder.mkdir(parents=True, exist_ok=True)
    labels = sorted({_label(r) for r in ok})
    numeric = [v.key for v in spec.vary
               if all(isinstance(r.get(v.key), int | float) and not isinstance(r.get(v.key), bool)
                      for r in ok)]
    written = []
    for column, title, _ in DISTRIBUTED:
        fig, ax = plt.subplots(figsize=(7.0, 4.0))
        values = [np.array([r[column] for r in ok if _label(r) == lab
                            and isinstance(r.get(column), int | float)]) for lab in labels]
        top = max((float(v.max()) for v in values if v.size), default=1.0) or 1.0
        bins = np.linspace(0.0, top * 1.05, 30)
        for lab, v in zip(labels, values, strict=True):
            ax.hist(v, bins=bins, histtype="step", linewidth=1.5, label=f"{lab} ({v.size})")
        if column == "time_above_0p4g_s":
            ax.axvline(TIME_ABOVE_BUDGET_S, color="grey", linestyle=":", linewidth=1)
        ax.set_xlabel(title)
        ax.set_ylabel("runs")
        ax.set_title(f"{spec.name}: {title}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        path = folder / f"{column}_histogram.png"
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    for key in numeric:
        fig, ax = plt.subplots(figsize=(7.0, 4.0))
        for lab in labels:
            mine = [r for r in ok if _label(r) == lab]
            ax.plot([r[key] for r in mine], [r["max_abs_e_y_m"] for r in mine], "o",
                    markersize=3, alpha=0.7, label=lab)
        ax.set_xlabel(key)
        ax.set_ylabel("max abs e_y [m]")
        ax.set_yscale("log")
        ax.set_title(f"{spec.name}: max abs e_y against {key}")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3, which="both")
        path = folder / f"max_abs_e_y_m_vs_{key.replace('.', '_')}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
