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


def _load_snapshots(out: Path) -> list[dict]:
    import numpy as np

    groups: dict[int, list] = {}
    for f in sorted((out / "snapshots").glob("snap_*_rank*.npz")):
        step = int(f.name.split("_")[1])
        groups.setdefault(step, []).append(np.load(f))
    snaps = []
    for step in sorted(groups):
        parts = groups[step]
        snaps.append({
            "step": step,
            "t": float(parts[0]["t"]),
            "points": np.concatenate([p["points"] for p in parts]),
            "phi": np.concatenate([p["phi"] for p in parts]),
            "v": np.concatenate([p["v"] for p in parts]),
        })  # fmt: skip
    return snaps


def _triangulation(snap: dict):
    """A valid (shared-vertex) triangulation of the per-cell snapshot data, and the
    vertex values of φ and v (continuous P1, so duplicates agree)."""
    import matplotlib.tri as mtri
    import numpy as np

    pts = snap["points"].reshape(-1, 2)
    key = np.round(pts, 12)
    uniq, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    tris = inverse.reshape(-1, 3)
    tri = mtri.Triangulation(uniq[:, 0], uniq[:, 1], tris)
    phi = snap["phi"].ravel()[first]
    v = snap["v"].reshape(-1, 2)[first]
    return tri, phi, v


def plot_snapshots(out: Path) -> list[Path]:
    """φ snapshots and streamlines coloured by |v| (paper figs 4–7), one PNG each kind."""
    import matplotlib.tri as mtri
    import numpy as np

    snaps = _load_snapshots(out)
    if not snaps:
        return []
    figdir = out / "figures"
    figdir.mkdir(exist_ok=True)
    n = len(snaps)
    paths = []
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.3), squeeze=False)
    for ax, s in zip(axes[0], snaps):
        tri, phi, _ = _triangulation(s)
        cs = ax.tricontourf(tri, phi, levels=np.linspace(-1.05, 1.05, 22), cmap="coolwarm", extend="both")
        ax.tricontour(tri, phi, levels=[0.0], colors="k", linewidths=0.8)
        ax.set_aspect("equal")
        ax.set_title(f"t = {s['t']:.4g}")
    fig.colorbar(cs, ax=axes[0].tolist(), shrink=0.8, label=r"$\varphi$")
    p = figdir / "phi_snapshots.png"
    fig.savefig(p, dpi=130)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.3), squeeze=False)
    for ax, s in zip(axes[0], snaps):
        tri, phi, v = _triangulation(s)
        pts = s["points"].reshape(-1, 2)
        vx, vy = v.T
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 80), np.linspace(lo[1], hi[1], 80))
        ix = mtri.LinearTriInterpolator(tri, vx)(gx, gy).filled(0.0)
        iy = mtri.LinearTriInterpolator(tri, vy)(gx, gy).filled(0.0)
        speed = np.hypot(ix, iy)
        if speed.max() > 0:
            strm = ax.streamplot(gx, gy, ix, iy, color=speed, cmap="viridis", density=1.2, linewidth=0.7)
            fig.colorbar(strm.lines, ax=ax, shrink=0.7, label="|v|")
        ax.tricontour(tri, phi, levels=[0.0], colors="k", linewidths=0.8)
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"t = {s['t']:.4g}")
    fig.tight_layout()
    p = figdir / "streamlines.png"
    fig.savefig(p, dpi=130)
    plt.close(fig)
    paths.append(p)
    return paths


def plot_timeseries(out: Path) -> Path | None:
    """Centroid, gap, vertical velocity, energies and mass drift over time."""
    path = out / "timeseries.csv"
    if not path.exists():
        return None
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return None

    def col(name: str) -> list[float]:
        return [float(r[name]) for r in rows] if name in rows[0] else []

    t = col("t")
    panels = [
        ("centroid_y", "structure centroid y"),
        ("gap_bottom_interp" if "gap_bottom_interp" in rows[0] else "gap_bottom", "gap to bottom wall"),
        ("velocity_y", "structure velocity y"),
        (None, "energies: E(t) − E(0)"),
        ("mass_drift_rel", r"relative drift of $\int\varphi$"),
        ("subiterations", "sub-iterations per step"),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6))
    for ax, (key, title) in zip(axes.ravel(), panels):
        if key is None:
            # ½∫G tr B carries a large constant (the paper's energy): plot changes
            for k in ("kinetic_energy", "elastic_energy", "interface_energy", "total_energy"):
                if col(k):
                    e = col(k)
                    ax.plot(t, [x - e[0] for x in e], label=k.replace("_energy", ""))
            ax.legend(fontsize=7)
        elif col(key):
            ax.plot(t, col(key))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("t")
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    p = out / "figures" / "timeseries.png"
    p.parent.mkdir(exist_ok=True)
    fig.savefig(p, dpi=130)
    plt.close(fig)
    return p


def plot_run(out: Path) -> list[Path]:
    """All figures of a run directory, from its files alone."""
    paths = plot_snapshots(out)
    ts = plot_timeseries(out)
    return paths + ([ts] if ts else [])
