"""Figures of the Monte Carlo study, from a run directory (results.json + series.npz).

- ``fig2_rmse_boxplots.png``: RMSE distributions per experiment x scenario x method (paper Fig. 2);
- ``fig3_extreme_histogram.png``: RMSE histogram and density of the extreme case, divergent runs
  (RMSE > 5 m) in one ">5" bin (paper Fig. 3);
- ``fig4_extreme_errors.png``: x, y, z errors over time (mean over runs) with the filters' 2 sigma
  envelopes, extreme case (paper Fig. 4);
- ``nees.png``: average NEES over runs with its 95 % chi-square band (beyond the paper);
- ``sweep_sigma_px.png``: median RMSE vs the sigma_px the filters assume, if the run has a sweep.

Without an extreme cell, Figs. 3 and 4 show the first cell. ``python -m gcs.study.figures DIR``.

The propagation study (``tagnav montecarlo --propagation``, docs/results.md) has its own:
``propagation_rmse.png``, ``propagation_yaw.png`` (box plots per model x twist input x
experiment x level) and ``propagation_errors.png`` (error, 3 sigma and NEES over time).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

COLORS = {"ekf": "tab:red", "tie": "tab:blue", "schmidt": "tab:green", "augmented": "tab:purple", "pnp": "tab:gray"}
LABELS = {"ekf": "EKF", "tie": "TIE-EKF", "schmidt": "Schmidt (consider) TIE", "augmented": "augmented TIE",
          "pnp": "per-frame PnP"}
FILTERS = ("ekf", "tie", "schmidt", "augmented")
LEVEL_ORDER = ["single-low", "single-high", "all-low", "all-high", "extreme"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _rmse(cell, m):
    return np.array([it[m]["rmse"] if it[m]["rmse"] is not None else np.inf for it in cell["per_iteration"]])


def _methods(cell, candidates=FILTERS):
    """The filters of ``candidates`` that a cell ran, in table order."""
    return [m for m in candidates if m in cell["per_iteration"][0]]


def _focus(cells):
    ext = [c for c in cells if c["scenario"] == "extreme" and not c["tag"]]
    return ext[0] if ext else cells[0]


def boxplots(cells, path: Path):
    plt = _plt()
    main = [c for c in cells if not c["tag"]]
    exps = list(dict.fromkeys(c["experiment"] for c in main))
    fig, axes = plt.subplots(1, len(exps), figsize=(5.0 * len(exps), 4.2), squeeze=False)
    for ax, e in zip(axes[0], exps):
        cs = sorted([c for c in main if c["experiment"] == e], key=lambda c: LEVEL_ORDER.index(c["scenario"])
                    if c["scenario"] in LEVEL_ORDER else 99)
        methods = _methods(cs[0], FILTERS + ("pnp",))
        w = 0.8 / len(methods)
        for j, m in enumerate(methods):
            data = [np.clip(_rmse(c, m), 0, 1e3) for c in cs]
            pos = np.arange(len(cs)) + (j - (len(methods) - 1) / 2) * w
            bp = ax.boxplot(data, positions=pos, widths=w * 0.9, patch_artist=True, showfliers=True,
                            flierprops=dict(markersize=2))
            for b in bp["boxes"]:
                b.set_facecolor(COLORS[m])
                b.set_alpha(0.6)
            ax.plot([], [], color=COLORS[m], lw=6, alpha=0.6, label=LABELS[m])
        ax.set_xticks(np.arange(len(cs)), [c["scenario"] for c in cs], rotation=20)
        ax.set_title(e)
        ax.set_ylabel("position RMSE (m)")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("RMSE of the 3D position per filter (cf. paper Fig. 2)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _kde(x, grid):
    x = x[np.isfinite(x)]
    if x.size < 2:
        return np.zeros_like(grid)
    h = 1.06 * x.std() * x.size ** (-0.2) or 1e-3       # Silverman's rule
    return np.exp(-0.5 * ((grid[:, None] - x[None]) / h) ** 2).sum(1) / (x.size * h * np.sqrt(2 * np.pi))


def histogram(cell, path: Path, limit: float = 5.0):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    bins = np.linspace(0, limit, 51)
    width = bins[1] - bins[0]
    grid = np.linspace(0, limit, 400)
    for m in _methods(cell):
        r = _rmse(cell, m)
        n_over = int(np.sum(r > limit))
        counts, _ = np.histogram(r[r <= limit], bins=bins)
        dens = counts / (len(r) * width)
        ax.bar(bins[:-1], dens, width=width, align="edge", color=COLORS[m], alpha=0.45,
               label=f"{LABELS[m]} (median {np.median(r):.2f} m, >5 m: {n_over})")
        ax.bar(limit + 2 * width, n_over / (len(r) * width), width=3 * width, color=COLORS[m], alpha=0.45)
        ax.plot(grid, _kde(r[r <= limit], grid) * np.mean(r <= limit), color=COLORS[m])
    ax.set_xticks(list(np.arange(0, limit + 0.01, 1.0)) + [limit + 2.5 * width],
                  [f"{v:g}" for v in np.arange(0, limit + 0.01, 1.0)] + [">5"])
    ax.set_xlabel("position RMSE (m)")
    ax.set_ylabel("density")
    ax.set_title(f"{cell['key']}: {cell['iterations']} iterations (cf. paper Fig. 3)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def errors_over_time(cell, series, path: Path):
    plt = _plt()
    t = series["time"][: cell["steps"] + 1]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for a, ax in enumerate(axes):
        for m in _methods(cell):
            mean = series[f"{cell['key']}|{m}|err_mean"][:, a]
            sd = series[f"{cell['key']}|{m}|err_std"][:, a]
            sig = series[f"{cell['key']}|{m}|sigma_rms"][:, a]
            ax.plot(t, mean, color=COLORS[m], lw=1.2, label=f"{LABELS[m]} mean error")
            ax.plot(t, 2 * sig, color=COLORS[m], lw=0.8, ls="--", label=f"{LABELS[m]} filter 2σ")
            ax.plot(t, -2 * sig, color=COLORS[m], lw=0.8, ls="--")
            ax.fill_between(t, mean - 2 * sd, mean + 2 * sd, color=COLORS[m], alpha=0.12,
                            label=f"{LABELS[m]} ±2 std over runs")
        ax.set_ylabel(f"{'xyz'[a]} error (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{cell['key']}: position error and 2σ envelopes (cf. paper Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def nees(cells, series, path: Path):
    plt = _plt()
    main = [c for c in cells if not c["tag"]]
    n = len(main)
    cols = min(4, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.8 * rows), squeeze=False, sharex=True)
    for ax, c in zip(axes.ravel(), main):
        t = series["time"][: c["steps"] + 1]
        for m in _methods(c):
            ax.semilogy(t, np.maximum(series[f"{c['key']}|{m}|nees_mean"], 1e-3), color=COLORS[m], lw=0.8,
                        label=LABELS[m])
        lo, hi = c["nees_band_95"]
        ax.axhspan(lo, hi, color="0.55", alpha=0.35, label="95 % band")
        ax.set_title(c["key"], fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("average NEES (6-dof pose) over runs, with the 95 % chi-square band of the average")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def sweep(cells, path: Path):
    plt = _plt()
    sw = [c for c in cells if c["tag"].startswith("sigma_px=")]
    groups = list(dict.fromkeys((c["experiment"], c["scenario"]) for c in sw))
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.4), squeeze=False)
    for ax, (e, lv) in zip(axes[0], groups):
        cs = sorted([c for c in sw if (c["experiment"], c["scenario"]) == (e, lv)], key=lambda c: c["sigma_px_assumed"])
        s = [c["sigma_px_assumed"] for c in cs]
        for m in [m for m in FILTERS if m in cs[0]["summary"]]:
            ax.plot(s, [c["summary"][m]["median"] for c in cs], "o-", color=COLORS[m], label=LABELS[m])
        ax.set_xscale("log")
        ax.set_xticks(s, [f"{v:g}" for v in s])
        ax.set_title(f"{e} {lv}", fontsize=9)
        ax.set_xlabel("σ_px assumed (px)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("median RMSE (m)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("filters assuming σ_px = 1, 3, 8 px (true noise 1 px)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def make_figures(run_dir) -> list[Path]:
    """Write the figures of a run directory; returns their paths."""
    d = Path(run_dir)
    doc = json.loads((d / "results.json").read_text())
    cells = doc["cells"]
    with np.load(d / "series.npz") as z:
        series = {k: z[k] for k in z.files}
    out = []
    main = [c for c in cells if not c["tag"]]
    if main:
        focus = _focus(main)
        for name, fn in (("fig2_rmse_boxplots.png", lambda p: boxplots(main, p)),
                         ("fig3_extreme_histogram.png", lambda p: histogram(focus, p)),
                         ("fig4_extreme_errors.png", lambda p: errors_over_time(focus, series, p)),
                         ("nees.png", lambda p: nees(main, series, p))):
            fn(d / name)
            out.append(d / name)
    if any(c["tag"].startswith("sigma_px=") for c in cells):
        sweep(cells, d / "sweep_sigma_px.png")
        out.append(d / "sweep_sigma_px.png")
    return out


# --------------------------------------------------------------------------- propagation study
RUN_COLORS = {"twist/ideal": "tab:blue", "twist-bias/ideal": "tab:cyan", "twist/gps-denied": "tab:red",
              "twist-bias/gps-denied": "tab:orange", "imu": "tab:green"}


def _run_color(label: str) -> str:
    return RUN_COLORS.get(label, "tab:gray")


def _cells_by_experiment(cells):
    exps = list(dict.fromkeys(c["experiment"] for c in cells))
    return exps, {e: sorted([c for c in cells if c["experiment"] == e],
                            key=lambda c: LEVEL_ORDER.index(c["scenario"]) if c["scenario"] in LEVEL_ORDER else 99)
                  for e in exps}


def propagation_boxplots(cells, path: Path, metric: str = "rmse", ylabel: str = "position RMSE (cm)",
                         scale: float = 100.0, title: str = "position RMSE per propagation model and twist input"):
    plt = _plt()
    exps, by = _cells_by_experiment(cells)
    fig, axes = plt.subplots(1, len(exps), figsize=(5.2 * len(exps), 4.4), squeeze=False)
    for ax, e in zip(axes[0], exps):
        cs = by[e]
        labels = [r[0] for r in cs[0]["runs"]]
        w = 0.8 / len(labels)
        for j, m in enumerate(labels):
            data = [np.clip([scale * (it[m][metric] if it[m][metric] is not None else np.inf)
                             for it in c["per_iteration"]], 0, 1e5) for c in cs]
            pos = np.arange(len(cs)) + (j - (len(labels) - 1) / 2) * w
            bp = ax.boxplot(data, positions=pos, widths=w * 0.9, patch_artist=True, showfliers=True,
                            flierprops=dict(markersize=2))
            for b in bp["boxes"]:
                b.set_facecolor(_run_color(m))
                b.set_alpha(0.65)
            ax.plot([], [], color=_run_color(m), lw=6, alpha=0.65, label=m)
        ax.set_xticks(np.arange(len(cs)), [c["scenario"] for c in cs], rotation=20)
        ax.set_yscale("log")
        ax.set_title(e)
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"{title} ({cells[0]['filter']} filter, {cells[0]['iterations']} runs per box)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def propagation_errors(cells, series, path: Path, level: str = "all-high"):
    """Per experiment (columns): RMS position error over the runs vs time, with the filters' RMS
    3 sigma (dashed), and the average NEES with its 95 % band, for one installation level."""
    plt = _plt()
    exps, by = _cells_by_experiment(cells)
    focus = {e: next((c for c in by[e] if c["scenario"] == level), by[e][-1]) for e in exps}
    fig, axes = plt.subplots(2, len(exps), figsize=(5.2 * len(exps), 6.4), squeeze=False, sharex="col")
    for j, e in enumerate(exps):
        c = focus[e]
        t = series["time"][: c["steps"] + 1]
        for m in (r[0] for r in c["runs"]):
            err = series[f"{c['key']}|{m}|pos_err_rms"]
            sig = series[f"{c['key']}|{m}|sigma_rms"]
            axes[0, j].semilogy(t, np.maximum(100 * err, 1e-2), color=_run_color(m), lw=1.0, label=m)
            axes[0, j].semilogy(t, np.maximum(300 * sig, 1e-2), color=_run_color(m), lw=0.7, ls="--")
            axes[1, j].semilogy(t, np.maximum(series[f"{c['key']}|{m}|nees_mean"], 1e-2), color=_run_color(m),
                                lw=0.8, label=m)
        lo, hi = c["nees_band_95"]
        axes[1, j].axhspan(lo, hi, color="0.55", alpha=0.35, label="95 % band")
        axes[0, j].set_title(f"{c['key']}: error (solid), filter 3σ (dashed)", fontsize=9)
        axes[1, j].set_title(f"{c['key']}: average NEES", fontsize=9)
        axes[0, j].set_ylabel("position error RMS over runs (cm)")
        axes[1, j].set_ylabel("NEES (6-dof)")
        axes[1, j].set_xlabel("time (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def make_propagation_figures(run_dir) -> list[Path]:
    """The propagation study's figures of a run directory (``tagnav montecarlo --propagation``):
    ``propagation_rmse.png`` (box plots of the position RMSE), ``propagation_yaw.png`` (of the yaw
    RMSE) and ``propagation_errors.png`` (error and NEES over time, all-high)."""
    d = Path(run_dir)
    cells = json.loads((d / "results.json").read_text())["cells"]
    with np.load(d / "series.npz") as z:
        series = {k: z[k] for k in z.files}
    out = [d / "propagation_rmse.png", d / "propagation_yaw.png", d / "propagation_errors.png"]
    propagation_boxplots(cells, out[0])
    propagation_boxplots(cells, out[1], metric="yaw_rmse_deg", ylabel="yaw RMSE (deg)", scale=1.0,
                         title="yaw RMSE per propagation model and twist input")
    propagation_errors(cells, series, out[2])
    return out


if __name__ == "__main__":  # pragma: no cover
    _doc = json.loads((Path(sys.argv[1]) / "results.json").read_text())
    for p in (make_propagation_figures if _doc.get("schema", "").endswith("propagation/1") else make_figures)(sys.argv[1]):
        print(p)
