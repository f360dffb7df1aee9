"""Figures rebuilt from result files (matplotlib, Agg backend)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

NORM_LABELS = {
    "grad_v_Linf": r"$\|\nabla v\|_{L^\infty}$",
    "Dt_phi_Linf": r"$\|D_t\varphi\|_{L^\infty}$",
    "phi_W14_pow4": r"$\|\varphi\|^4_{W^{1,4}}$",
}


def read_csv(path: Path) -> list[dict[str, float]]:
    with open(path, newline="") as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot_convergence(out: Path) -> Path:
    """``convergence.png``: relative errors vs h with a slope-2 reference, from ``convergence.json``."""
    data = json.loads((out / "convergence.json").read_text())
    levels = data["levels"]
    h = [lv["h"] for lv in levels]
    fig, ax = plt.subplots(figsize=(5, 4))
    for key, label, marker in (("e_v", "$e_v$", "o"), ("e_B", "$e_B$", "s"), ("e_phi", r"$e_\varphi$", "^")):
        ax.loglog(h, [lv[key] for lv in levels], marker=marker, label=label)
    if len(h) > 1:
        e0 = max(lv["e_v"] for lv in levels[:1])
        ax.loglog(h, [e0 * (hi / h[0]) ** 2 for hi in h], "k--", lw=1, label="slope 2")
    ax.set_xlabel(r"$h = \Delta t$")
    ax.set_ylabel("relative $L^2$ error at $T$")
    ax.set_title(data["case"])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = out / "convergence.png"
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path


def plot_norms(out: Path) -> Path:
    """``norms.png``: the norms the analysis assumes bounded, over time, per level (paper fig. 3)."""
    rows = read_csv(out / "norms.csv")
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for level in sorted({int(r["level"]) for r in rows}):
        sel = [r for r in rows if int(r["level"]) == level]
        t = [r["t"] for r in sel]
        for ax, key in zip(axes, NORM_LABELS):
            ax.plot(t, [r[key] for r in sel], marker=".", label=f"level {level}")
    for ax, (key, label) in zip(axes, NORM_LABELS.items()):
        ax.set_xlabel("t")
        ax.set_title(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    path = out / "norms.png"
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
