"""Distribution figures of a study's rows. Each takes ``ax=None``, returns the figure, never calls ``show()``.

- :func:`plot_agreement_distribution`: per QP / MPC controller, the distribution of
  ``max ||u - u_law||`` over the cells (log scale), split into the part in
  ``range(CB^T)`` (which costs) and the total;
- :func:`plot_spectral_radius`: histogram of the spectral radius of the law's
  closed loop (the model's law on the true plant), one per mismatch level;
- :func:`plot_cost_vs_horizon`: MPC's closed-loop cost over the law's, median and
  quartiles, against the horizon ``N``, one line per mismatch level;
- :func:`plot_unstable_share`: the share of plants the law leaves unstable, against
  the model mismatch, with a 95 % Wilson interval;
- :func:`plot_study`: all four, written as PNG files into a folder.

matplotlib is imported lazily (headless: the Agg backend), as in :mod:`perfect_control.plotting`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...plotting import _pyplot, save_figure

__all__ = [
    "plot_agreement_distribution",
    "plot_spectral_radius",
    "plot_cost_vs_horizon",
    "plot_unstable_share",
    "plot_study",
    "FLOOR",
]

#: Deviations below this are drawn at this value (an exact zero has no logarithm).
FLOOR = 1e-17

#: Spectral radii above this are counted in the histogram's last bin.
RHO_CLIP = 3.0


def _version(text: str) -> tuple[int, int]:
    major, minor = (text.split(".") + ["0"])[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)


def _axes(ax, figsize=(7.0, 4.2)):
    if ax is not None:
        return ax.figure, ax
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    return fig, ax


def _ok(frame):
    return frame[frame["status"] == "ok"]


def _empty(ax, text: str):
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_agreement_distribution(frame, ax=None):
    """Box plots of ``max ||du||`` and its ``range(CB^T)`` part per controller (QP and MPC cells)."""
    fig, ax = _axes(ax, (7.5, 0.5 + 0.55 * max(2, frame["controller"].nunique())))
    rows = _ok(frame)
    rows = rows[rows["controller_kind"] != "law"]
    labels = sorted(rows["controller"].unique())
    if not labels:
        _empty(ax, "no QP or MPC cells")
        return fig
    data_total = [np.maximum(rows.loc[rows["controller"] == lab, "max_du"].to_numpy(float), FLOOR) for lab in labels]
    data_range = [np.maximum(rows.loc[rows["controller"] == lab, "max_du_range"].to_numpy(float), FLOOR)
                  for lab in labels]
    pos = np.arange(len(labels))
    import matplotlib

    horizontal = {"orientation": "horizontal"} if _version(matplotlib.__version__) >= (3, 10) else {"vert": False}
    style = {**horizontal, "widths": 0.32, "showfliers": True, "flierprops": {"markersize": 2, "alpha": 0.4}}
    b1 = ax.boxplot(data_total, positions=pos + 0.18, patch_artist=True, **style)
    b2 = ax.boxplot(data_range, positions=pos - 0.18, patch_artist=True, **style)
    for patch in b1["boxes"]:
        patch.set_facecolor("tab:blue")
        patch.set_alpha(0.5)
    for patch in b2["boxes"]:
        patch.set_facecolor("tab:orange")
        patch.set_alpha(0.5)
    ax.set_yticks(pos, labels)
    ax.set_xscale("log")
    ax.axvline(1e-7, color="0.3", ls="--", lw=0.8)
    ax.legend([b1["boxes"][0], b2["boxes"][0]], ["max ||u - u_law||", "part in range(CB^T)"], loc="best",
              fontsize="small")
    ax.set_xlabel(f"over the cells' closed loops (values below {FLOOR:g} drawn at it; dashed: 1e-7)")
    ax.set_title("Agreement with the law per controller and solver")
    return fig


def _one_per_plant(frame):
    """The finished cells that say something about the law's loop: the law's own, else one per plant cell."""
    rows = _ok(frame)
    law = rows[rows["controller_kind"] == "law"]
    return law if len(law) else rows.drop_duplicates(["plant", "plant_index", "mismatch", "seed"])


def plot_spectral_radius(frame, ax=None):
    """Histogram of the spectral radius of the law's closed loop, one outline per mismatch level."""
    fig, ax = _axes(ax)
    rows = _one_per_plant(frame)
    if not len(rows):
        _empty(ax, "no finished cells")
        return fig
    rho = rows["spectral_radius_true"].to_numpy(float)
    top = min(RHO_CLIP, max(1.5, float(np.nanmax(rho)) * 1.02))
    bins = np.linspace(0.0, top, 61)
    for eps, group in rows.groupby("mismatch", sort=True):
        values = np.minimum(group["spectral_radius_true"].to_numpy(float), top * (1 - 1e-9))
        unstable = float(np.mean(values >= 1.0))
        ax.hist(values, bins=bins, histtype="step", lw=1.4,
                label=f"mismatch {eps:g}: {len(group)} cells, {unstable:.0%} unstable")
    ax.axvline(1.0, color="k", ls="--", lw=0.8)
    ax.set_xlabel(f"spectral radius under the law (the model's law on the true plant; > {top:g}: last bin)")
    ax.set_ylabel("cells")
    ax.set_title("Stability of the law over the plant family")
    ax.legend(fontsize="small")
    return fig


def plot_cost_vs_horizon(frame, axes=None):
    """MPC's closed-loop cost over the law's (median, quartiles) against the horizon N.

    Two panels: the cells whose closed loop under the law is stable, and those where it is
    not (there the law's cost grows without bound and the ratio says little but "MPC stabilises").
    ``axes``: two axes to draw on, or ``None`` for a new figure.
    """
    if axes is None:
        plt = _pyplot()
        fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2), layout="constrained")
    else:
        fig = axes[0].figure
    rows = _ok(frame)
    rows = rows[rows["controller_kind"] == "mpc"]
    if not len(rows):
        for ax in axes:
            _empty(ax, "no MPC cells")
        return fig
    stable = rows["spectral_radius_true"].to_numpy(float) < 1.0
    for ax, part, title in ((axes[0], rows[stable], "law stable"), (axes[1], rows[~stable], "law unstable")):
        for eps, group in part.groupby("mismatch", sort=True):
            ns, med, lo, hi = [], [], [], []
            for n_h, sub in group.groupby("horizon", sort=True):
                with np.errstate(divide="ignore", invalid="ignore"):
                    ratio = sub["cost"].to_numpy(float) / sub["cost_law"].to_numpy(float)
                ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
                if ratio.size:
                    q = np.percentile(ratio, [25, 50, 75])
                    ns.append(int(n_h))
                    lo.append(q[0])
                    med.append(q[1])
                    hi.append(q[2])
            if ns:
                line = ax.plot(ns, med, "o-", label=f"mismatch {eps:g}")[0]
                ax.fill_between(ns, lo, hi, color=line.get_color(), alpha=0.12)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel("MPC horizon N")
        cells = len(part)
        ax.set_title(f"{title} ({cells} MPC cells)")
        if cells:
            ax.legend(fontsize="small")
        else:
            _empty(ax, "no cells")
    axes[0].set_ylabel("J_MPC / J_law (closed loop, from k = d)")
    fig.suptitle("MPC cost relative to the law: median and quartiles")
    return fig


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def plot_unstable_share(frame, ax=None):
    """The share of plants whose closed loop under the law is unstable, against the model mismatch."""
    fig, ax = _axes(ax)
    rows = _one_per_plant(frame)
    if not len(rows):
        _empty(ax, "no finished cells")
        return fig
    eps, share, lo, hi = [], [], [], []
    for e, group in rows.groupby("mismatch", sort=True):
        unstable = int((group["spectral_radius_true"].to_numpy(float) >= 1.0).sum())
        a, b = _wilson(unstable, len(group))
        eps.append(float(e))
        share.append(unstable / len(group))
        lo.append(a)
        hi.append(b)
    share, lo, hi = np.array(share), np.array(lo), np.array(hi)
    ax.errorbar(eps, share, yerr=[share - lo, hi - share], fmt="o-", capsize=3)
    ax.set_xlabel("relative model mismatch eps (||A_true - A|| <= eps ||A||, same for B)")
    ax.set_ylabel("share of plants unstable under the law")
    ax.set_ylim(0, max(0.05, float(np.nanmax(hi)) * 1.15))
    ax.set_title("Unstable closed loops against model mismatch (95 % Wilson interval)")
    return fig


_FIGURES = {
    "study-agreement.png": plot_agreement_distribution,
    "study-spectral-radius.png": plot_spectral_radius,
    "study-cost-vs-horizon.png": plot_cost_vs_horizon,
    "study-unstable-vs-mismatch.png": plot_unstable_share,
}


def plot_study(frame, folder: str | Path, prefix: str = "") -> list[Path]:
    """Write the four figures as PNG files into ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    return [save_figure(draw(frame), folder / f"{prefix}{name}") for name, draw in _FIGURES.items()]
