"""The report's figures, drawn with matplotlib's object API (no pyplot, no display, no global state).

Each function takes the data a cell or fit wrote and returns a :class:`matplotlib.figure.Figure`.
"""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import FixedFormatter, FixedLocator, NullFormatter

__all__ = ["context_scales_figure", "coverage_figure", "energy_figure", "khat_figure", "learning_curve_figure",
           "pair_figure", "prior_posterior_figure", "learning_curve_figure", "response_figure", "error_distributions", "example_pairs", "pit_figure",
           "platoon_figure", "png", "ppc_figure", "rank_figure", "trace_figure", "training_curve"]

RESIDUAL_COLOURS = {"gibbs": "#1b9e77", "matern52": "#d95f02", "se": "#7570b3", "white": "#888888"}
RESIDUAL_LABEL = {"gibbs": "Gibbs", "matern52": "Matérn-5/2", "se": "SE", "white": "white"}
STATE_LABEL = {"a": "acceleration (m/s²)", "v": "speed (m/s)", "s": "gap (m)"}


def png(fig: Figure, dpi: int = 90) -> bytes:
    """The figure as PNG bytes."""
    buf = io.BytesIO()
    # a constrained layout already fits every label inside the canvas; "tight" would draw the figure twice
    tight = None if fig.get_layout_engine() is not None else "tight"
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches=tight)
    return buf.getvalue()


def error_distributions(scores: pd.DataFrame) -> Figure:
    """Box plots of the per-start scores, one panel per metric and state, one box per model (Figure 5)."""
    from bayes_cf.evaluation.protocol import MEAN_ORDER, METRICS, RESIDUAL_ORDER, column_label

    df = scores.copy()
    if "method" not in df:
        df["method"] = "map"
    models = (df[["model", "mean", "residual", "method"]].drop_duplicates()
              .assign(col=lambda d: [column_label(m, k) for m, k in zip(d["mean"], d["method"])])
              .assign(_m=lambda d: d["mean"].map({m: i for i, m in enumerate(MEAN_ORDER)}).fillna(99),
                      _r=lambda d: d["residual"].map({r: i for i, r in enumerate(RESIDUAL_ORDER)}).fillna(99))
              .sort_values(["_m", "mean", "method", "_r"]))
    labels = [f"{c} · {RESIDUAL_LABEL.get(r, r)}" for c, r in zip(models["col"], models["residual"])]
    fig = Figure(figsize=(max(9.0, 0.55 * len(models) * 3), 9.0), layout="constrained")
    axes = fig.subplots(3, 3)
    for i, metric in enumerate(METRICS):
        for j, state in enumerate(("a", "v", "s")):
            ax = axes[i, j]
            sub = df[(df["metric"] == metric) & (df["state"] == state)]
            data = [sub.loc[(sub["model"] == m) & (sub["method"] == k), "value"].to_numpy()
                    for m, k in zip(models["model"], models["method"])]
            bp = ax.boxplot(data, patch_artist=True, showfliers=False, widths=0.6)
            for patch, r in zip(bp["boxes"], models["residual"]):
                patch.set_facecolor(RESIDUAL_COLOURS.get(r, "#cccccc"))
                patch.set_alpha(0.75)
            ax.set_title(f"{metric}({state})", fontsize=10)
            ax.set_xticks(range(1, len(labels) + 1))
            ax.set_xticklabels(labels if i == 2 else [""] * len(labels), rotation=90, fontsize=7)
            ax.tick_params(axis="y", labelsize=8)
            ax.grid(axis="y", alpha=0.3)
    from matplotlib.patches import Patch

    used = list(dict.fromkeys(models["residual"]))
    fig.legend(handles=[Patch(facecolor=RESIDUAL_COLOURS.get(r, "#cccccc"), alpha=0.75, label=RESIDUAL_LABEL.get(r, r))
                        for r in used], loc="outside upper right", ncols=len(used), fontsize=8)
    fig.suptitle("Error distributions over forecast starts (lower is better)")
    return fig


def context_scales_figure(cs: pd.DataFrame, title: str, max_points: int = 20000, seed: int = 0) -> Figure:
    """Learned lengthscale against gap, closing speed, speed and acceleration: marginal histograms on
    the diagonal, pairwise densities below it (Figure 2)."""
    cols = [("l", "lengthscale l (s)"), ("s", "gap s (m)"), ("dv", "closing speed dv (m/s)"), ("v", "speed v (m/s)"),
            ("a", "acceleration a (m/s²)")]
    df = cs if len(cs) <= max_points else cs.sample(max_points, random_state=seed)
    n = len(cols)
    fig = Figure(figsize=(1.8 * n, 1.8 * n), layout="constrained")
    axes = fig.subplots(n, n)
    for i, (ci, li) in enumerate(cols):
        for j, (cj, lj) in enumerate(cols):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(df[ci].to_numpy(), bins=40, histtype="stepfilled", color="#1b9e77", alpha=0.8)
            else:
                x, y = df[cj].to_numpy(), df[ci].to_numpy()
                ax.hist2d(x, y, bins=40, cmap="viridis", cmin=1)
            if i == n - 1:
                ax.set_xlabel(lj, fontsize=8)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(li, fontsize=8)
            elif j > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{title}: learned lengthscale against the driving context")
    return fig


def example_pairs(ex: dict, title: str) -> Figure:
    """Rollouts of gap, speed and acceleration against the truth, the simulated ``l(t)`` and
    ``sigma(t)``, and the residual kernel over the horizon, for each example pair (Figure 4)."""
    P = len(ex["pair_id"])
    has_scales = "l" in ex
    ncol = 5
    fig = Figure(figsize=(3.2 * ncol, 2.6 * P), layout="constrained")
    axes = np.atleast_2d(fig.subplots(P, ncol))
    t, th = ex["t"], ex["hist_t"]
    for i in range(P):
        for j, st in enumerate(("s", "v", "a")):
            ax = axes[i, j]
            sims = ex[f"sim_{st}"][i]
            ax.plot(t, sims.T, color="#1f77b4", alpha=max(0.04, min(0.3, 8.0 / len(sims))), lw=0.7)
            lo, hi = np.quantile(sims, [0.05, 0.95], axis=0)
            ax.plot(t, lo, color="#1f77b4", lw=1, ls="--")
            ax.plot(t, hi, color="#1f77b4", lw=1, ls="--")
            ax.plot(th, ex[f"hist_{st}"][i], color="k", lw=1.2)
            ax.plot(t, ex[f"true_{st}"][i], color="k", lw=1.5, label="recorded")
            ax.axvline(0, color="#999999", lw=0.8)
            ax.set_title(f"pair {ex['pair_id'][i]}: {STATE_LABEL[st]}", fontsize=9)
            ax.tick_params(labelsize=7)
        ax = axes[i, 3]
        if has_scales:
            for key, colour, lab in (("l", "#1b9e77", "l(t) (s)"), ("sigma", "#d95f02", "σ(t) (m/s²)")):
                q = np.quantile(ex[key][i], [0.05, 0.5, 0.95], axis=0)
                ax.fill_between(t, q[0], q[2], color=colour, alpha=0.25)
                ax.plot(t, q[1], color=colour, lw=1.5, label=lab)
            ax.legend(fontsize=7)
            ax.set_title("simulated l(t), σ(t): median, 90 %", fontsize=9)
        else:
            ax.text(0.5, 0.5, "stationary residual:\nl and σ are constants", ha="center", va="center", fontsize=9,
                    transform=ax.transAxes)
            ax.set_axis_off()
        ax.tick_params(labelsize=7)
        ax = axes[i, 4]
        im = ax.imshow(ex["K"][i], cmap="magma", origin="upper", extent=(t[0], t[-1], t[-1], t[0]))
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=7)
        ax.set_title("K over the horizon (m²/s⁴)", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in axes[-1, :4]:
        ax.set_xlabel("seconds after the start", fontsize=8)
    fig.suptitle(f"{title}: {ex['sim_a'].shape[1]} rollouts per example pair against the record")
    return fig


def platoon_figure(pl: dict, title: str, lines: int = 10) -> Figure:
    """The platoon's speed, gap and closing-speed traces and its time-space diagram (Figure 3)."""
    t, v, p = pl["t"], pl["v"], pl["p"]
    gap, dv = pl["gap"], pl["dv"]
    N = gap.shape[0]
    pick = np.unique(np.linspace(0, N - 1, min(lines, N)).round().astype(int))
    fig = Figure(figsize=(14, 7.5), layout="constrained")
    axes = fig.subplots(2, 2)
    cmap = __import__("matplotlib").colormaps["viridis"]
    ax = axes[0, 0]
    ax.plot(t, v[0], color="k", lw=1.5, label="leader")
    for k in pick:
        ax.plot(t, v[k + 1], color=cmap(k / max(N - 1, 1)), lw=0.9)
    ax.set_ylabel("speed (m/s)")
    ax.legend(fontsize=8)
    for ax, arr, lab in ((axes[0, 1], gap, "gap (m)"), (axes[1, 0], dv, "closing speed (m/s)")):
        for k in pick:
            ax.plot(t, arr[k], color=cmap(k / max(N - 1, 1)), lw=0.9)
        ax.set_ylabel(lab)
    for ax in (axes[0, 0], axes[0, 1], axes[1, 0]):
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    ax = axes[1, 1]
    T = np.broadcast_to(t, p.shape)
    sc = ax.scatter(T.ravel(), p.ravel(), c=v.ravel(), s=0.3, cmap="RdYlGn", vmin=0, vmax=max(float(v.max()), 1.0),
                    rasterized=True)
    fig.colorbar(sc, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_title("time-space diagram", fontsize=10)
    fig.suptitle(f"{title}: platoon of {N} followers ({len(pick)} drawn; colour = place in the platoon)")
    return fig


def training_curve(history: list, title: str) -> Figure:
    """Training and validation NLL per epoch."""
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.subplots()
    ep = [h["epoch"] for h in history]
    for key, lab in (("train_nll", "train"), ("val_nll", "validation")):
        if history and key in history[0]:
            ax.plot(ep, [h[key] for h in history], marker="o", ms=3, label=lab)
    ax.set_xlabel("epoch")
    ax.set_ylabel("NLL per step")
    ax.legend()
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10)
    return fig


def trace_figure(idata, names: list, title: str) -> Figure:
    """ArviZ trace plot (densities per chain, and the chains' draws) of the named parameters."""
    import arviz as az

    fig = Figure(figsize=(11, 1.9 * len(names)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(names), 2))
    az.plot_trace(idata, var_names=names, axes=axes, compact=False, show=False)
    fig.suptitle(f"{title}: trace")
    return fig


def rank_figure(idata, names: list, title: str) -> Figure:
    """ArviZ rank plots: uniform bars per chain when the chains mix."""
    import arviz as az

    n = len(names)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig = Figure(figsize=(3.3 * cols, 2.6 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    az.plot_rank(idata, var_names=names, ax=axes[:n], show=False)
    for ax in axes[n:]:
        ax.set_axis_off()
    fig.suptitle(f"{title}: rank plots")
    return fig


def ppc_figure(idata, title: str, draws: int = 50) -> Figure:
    """ArviZ posterior predictive check of the observed accelerations."""
    import arviz as az

    from bayes_cf.fitting.inference_data import observed_name

    fig = Figure(figsize=(6.5, 3.8), layout="constrained")
    ax = fig.subplots()
    n = int(idata.posterior_predictive.sizes["chain"] * idata.posterior_predictive.sizes["draw"])
    az.plot_ppc(idata, var_names=[observed_name(idata)], ax=ax, num_pp_samples=min(draws, n), random_seed=0, show=False)
    ax.set_title(f"{title}: posterior predictive check", fontsize=10)
    ax.set_xlabel("acceleration (m/s²)")
    return fig


def _calibration_models(cal: pd.DataFrame) -> list:
    keys = [k for k in ("model", "method") if k in cal]
    return list(dict.fromkeys(map(tuple, cal[keys].to_numpy())))


def coverage_figure(cal: pd.DataFrame) -> Figure:
    """Coverage of the central 50 % and 90 % intervals against the horizon, one line per model, one
    panel per state and level; the nominal level dashed."""
    models = _calibration_models(cal)
    fig = Figure(figsize=(12.0, 6.5), layout="constrained")
    axes = fig.subplots(2, 3, sharex=True)
    cmap = __import__("matplotlib").colormaps["tab20"]
    for i, (col, level) in enumerate((("cov90", 0.9), ("cov50", 0.5))):
        for j, state in enumerate(("a", "v", "s")):
            ax = axes[i, j]
            sub = cal[cal["state"] == state]
            for c, key in enumerate(models):
                g = sub[(sub["model"] == key[0]) & ((sub["method"] == key[1]) if len(key) > 1 else True)]
                g = g.groupby("lead")[[col, "n"]].apply(lambda d: np.average(d[col], weights=d["n"]))
                label = f"{key[0]} ({key[1]})" if len(key) > 1 and key[1] != "map" else key[0]
                ax.plot(g.index, g.to_numpy(), color=cmap(c % 20), lw=1.2, label=label if i == j == 0 else None)
            ax.axhline(level, color="k", ls="--", lw=0.8)
            ax.set_ylim(0, 1.02)
            ax.set_title(f"{int(level * 100)} % interval, {STATE_LABEL[state]}", fontsize=9)
            ax.grid(alpha=0.3)
            if i == 1:
                ax.set_xlabel("horizon (s)")
    fig.legend(loc="outside right upper", fontsize=7)
    fig.suptitle("Coverage of the rollouts' central intervals against the horizon (nominal dashed)")
    return fig


def pit_figure(cal: pd.DataFrame) -> Figure:
    """PIT histograms per model (rows) and state (columns), over all starts and horizon steps; a flat
    histogram at 1 is calibrated, a U shape under-dispersed, a hump over-dispersed."""
    models = _calibration_models(cal)
    bins = [c for c in cal.columns if c.startswith("pit_")]
    fig = Figure(figsize=(7.5, max(2.0, 1.1 * len(models) + 0.8)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(models), 3, sharex=True, squeeze=False))
    width = 1.0 / len(bins)
    for i, key in enumerate(models):
        for j, state in enumerate(("a", "v", "s")):
            ax = axes[i, j]
            g = cal[(cal["state"] == state) & (cal["model"] == key[0])
                    & ((cal["method"] == key[1]) if len(key) > 1 else True)]
            counts = g[bins].sum().to_numpy(float)
            dens = counts / max(counts.sum(), 1) / width
            ax.stairs(dens, np.arange(len(bins) + 1) * width, fill=True, color="#7570b3", alpha=0.8)
            ax.axhline(1.0, color="k", ls="--", lw=0.7)
            ax.set_yticks([])
            if i == 0:
                ax.set_title(STATE_LABEL[state], fontsize=8)
            if j == 0:
                label = f"{key[0]} ({key[1]})" if len(key) > 1 and key[1] != "map" else key[0]
                ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=7)
    fig.suptitle("PIT of the record among the rollouts (all starts and steps)", fontsize=10)
    return fig


def response_figure(responses: dict) -> Figure:
    """Each model's mean acceleration against the gap (``dv = 0``) and the closing speed (median gap), at the
    median speed of the pairs it was checked on (``responses``: model name -> the ``response`` of
    :func:`~bayes_cf.model.diagnostics.mean_diagnostics`)."""
    fig = Figure(figsize=(11.0, 4.0), layout="constrained")
    ax_s, ax_dv = fig.subplots(1, 2)
    cmap = __import__("matplotlib").colormaps["tab20"]
    for c, (name, r) in enumerate(responses.items()):
        style = "-" if name.startswith("idm") else "--"
        ax_s.plot(r["gap"]["x"], r["gap"]["a"], style, color=cmap(c % 20), lw=1.3, label=name)
        ax_dv.plot(r["closing_speed"]["x"], r["closing_speed"]["a"], style, color=cmap(c % 20), lw=1.3)
    ax_s.set_xlabel("gap s (m), dv = 0")
    ax_dv.set_xlabel("closing speed dv (m/s), median gap")
    for ax in (ax_s, ax_dv):
        ax.set_ylabel("mean acceleration (m/s²)")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize=7)
    fig.suptitle("Response of the mean to the gap and the closing speed (flat: degenerate)", x=0.4)
    return fig


def learning_curve_figure(curve: pd.DataFrame) -> Figure:
    """CRPS(v) and CRPS(s) against hours of training data, one line per series (``curve``: columns ``series,
    oracle, hours, seed, crps_v, crps_s``); the oracle, which trains on nothing, as a dashed line."""
    fig = Figure(figsize=(11.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2)
    cmap = __import__("matplotlib").colormaps["tab10"]
    fitted = curve[~curve["oracle"]]
    for c, (name, g) in enumerate(fitted.groupby("series", sort=True)):
        g = g.groupby("hours")[["crps_v", "crps_s"]].mean()
        for ax, col in zip(axes, ("crps_v", "crps_s")):
            ax.plot(g.index, g[col], "o-", color=cmap(c % 10), lw=1.3, ms=4, label=name if ax is axes[0] else None)
    for ax, col, state in zip(axes, ("crps_v", "crps_s"), ("speed (m/s)", "gap (m)")):
        if curve["oracle"].any():
            ax.axhline(curve.loc[curve["oracle"], col].mean(), color="k", ls="--", lw=0.9,
                       label="oracle" if ax is axes[0] else None)
        ax.set_xscale("log")
        # the measured hours as the ticks (a log axis's own minor labels overlap over a short range)
        hours = sorted(fitted["hours"].dropna().unique())
        ax.xaxis.set_major_locator(FixedLocator(hours))
        ax.xaxis.set_major_formatter(FixedFormatter([f"{h:.2g}" for h in hours]))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("hours of training data")
        ax.set_ylabel(f"CRPS, {state}")
        ax.grid(alpha=0.3, which="both")
    fig.legend(loc="outside right upper", fontsize=7)
    fig.suptitle("Learning curves: CRPS on the test pairs against the training data", x=0.4)
    return fig


def pair_figure(idata, names: list, title: str, max_points: int = 1000) -> Figure:
    """Pairwise posterior scatter of the named parameters (the a-b and v0-T correlations show here)."""
    post = idata.posterior
    flat = {n: post[n].values.reshape(-1) for n in names if n in post and post[n].ndim == 2}
    names = list(flat)
    k = len(names)
    fig = Figure(figsize=(2.1 * k, 2.1 * k), layout="constrained")
    axes = np.atleast_2d(fig.subplots(k, k, squeeze=False))
    idx = np.random.default_rng(0).permutation(len(next(iter(flat.values()))))[:max_points]
    for i, ni in enumerate(names):
        for j, nj in enumerate(names):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(flat[ni], bins=30, histtype="stepfilled", color="#1b9e77", alpha=0.8)
                ax.set_yticks([])
                ax.set_title(ni, fontsize=8)
            else:
                r = float(np.corrcoef(flat[nj], flat[ni])[0, 1])
                ax.scatter(flat[nj][idx], flat[ni][idx], s=2, alpha=0.4, color="#1b9e77")
                ax.set_title(f"r = {r:+.2f}", fontsize=7)
            if i == k - 1:
                ax.set_xlabel(nj, fontsize=8)
            if j == 0 and i > 0:
                ax.set_ylabel(ni, fontsize=8)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"{title}: pairwise posterior (correlation r)", fontsize=10)
    return fig


def energy_figure(idata, title: str) -> Figure:
    """ArviZ energy plot: the marginal energy and its transitions (similar widths: the sampler explores)."""
    import arviz as az

    fig = Figure(figsize=(5.5, 3.5), layout="constrained")
    ax = fig.subplots()
    az.plot_energy(idata, ax=ax, show=False)
    ax.set_title(f"{title}: energy", fontsize=10)
    return fig


def prior_posterior_figure(idata, names: list, title: str) -> Figure:
    """Prior (grey) against posterior (green) density per parameter, the prior shown over its 1st-99th
    percentile: how much the data moved each parameter."""
    names = [n for n in names if n in idata.posterior and "prior" in idata.groups() and n in idata.prior]
    k = max(len(names), 1)
    cols = min(k, 4)
    rows = -(-k // cols)
    fig = Figure(figsize=(3.0 * cols, 2.3 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, n in zip(axes, names):
        pr = np.asarray(idata.prior[n].values, float).reshape(-1)
        po = np.asarray(idata.posterior[n].values, float).reshape(-1)
        lo, hi = np.quantile(np.r_[np.quantile(pr, [0.01, 0.99]), po], [0.0, 1.0])
        bins = np.linspace(lo, hi, 60)
        ax.hist(np.clip(pr, lo, hi), bins=bins, density=True, histtype="stepfilled", color="0.6", alpha=0.6,
                label="prior")
        ax.hist(po, bins=bins, density=True, histtype="stepfilled", color="#1b9e77", alpha=0.8, label="posterior")
        ax.set_title(n, fontsize=9)
        ax.set_yticks([])
        ax.tick_params(labelsize=7)
    for ax in axes[len(names):]:
        ax.set_axis_off()
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{title}: prior against posterior", fontsize=10)
    return fig


def khat_figure(khats: dict, title: str) -> Figure:
    """Pareto k of PSIS-LOO per left-out unit (``khats``: label -> series), with the 0.7 reliability line."""
    fig = Figure(figsize=(9.0, 3.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(khats)))
    for ax, (label, k) in zip(axes, khats.items()):
        v = np.asarray(k, float)
        ax.scatter(np.arange(len(v)), v, s=8, color=np.where(v > 0.7, "#d95f02", "#1b9e77"))
        ax.axhline(0.7, color="k", ls="--", lw=0.8)
        ax.axhline(0.5, color="0.5", ls=":", lw=0.8)
        ax.set_title(f"leave one {label} out ({len(v)})", fontsize=9)
        ax.set_xlabel(label)
        ax.set_ylabel("Pareto k")
    fig.suptitle(f"{title}: PSIS-LOO Pareto k (above 0.7: the estimate is unreliable)", fontsize=10)
    return fig
