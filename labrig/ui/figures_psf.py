"""Figures of PSF fits (matplotlib, Agg, no global pyplot state): profile with posterior band and residuals,
and a corner plot of the posterior. Each function returns a :class:`matplotlib.figure.Figure`; saving it
is the caller's business (``fig.savefig(path)``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from labrig.errors import InputError
from labrig.ui.plotting import figure

__all__ = ["profile_figure", "corner_figure"]


def checks_text(fit: Any) -> str:
    """The fit's checks for a figure: the flags in one line, then each warning's first clause with its numbers
    (e.g. "not adequate: chi^2/dof = 616 with the stated noise ..."), shortened to fit a panel."""
    checks = getattr(fit, "checks", None)
    if checks is None:
        return "checks: not recorded"
    lines = [checks.line()]
    for w in checks.warnings:
        lines.append(w if len(w) <= 110 else w[:107] + "...")
    return "\n".join(lines)


def estimates_text(fit: Any) -> str:
    """The fit's shape parameters (and mueff where derived) as "name median (95 % interval) unit"."""
    from labrig.analysis.psf_fit import param_unit
    from labrig.numfmt import format_estimate

    items = [(n, p) for n, p in fit.params.items() if n not in ("amplitude",)]
    items += list(getattr(fit, "derived", {}).items())
    return ", ".join(f"{n} {format_estimate(p['median'], *p['ci95'], unit=param_unit(n))}" for n, p in items)


def profile_figure(profile: Any, fit: Any, model: Any, *, n_draws: int = 400, title: str | None = None) -> Any:
    """PSF on a log scale: data with 1-sigma bars, posterior median and 68/95 % bands, residuals below, and the
    fit's checks (converged, informative, adequate, identifiable, with what failed) in a box, red where a
    check failed.

    Parameters
    ----------
    profile : RadialProfile (or object with r_mm, value, sigma).
    fit : PSFFit of ``model`` on that profile.
    model : the PSFModel used.
    n_draws : posterior samples for the bands.
    title : optional title (default: model, channel and medians).

    Returns
    -------
    matplotlib Figure with two axes (profile, normalized residuals).
    """
    from labrig.analysis.psf_fit import predict

    r = np.asarray(profile.r_mm, dtype=float)
    y = np.asarray(profile.value, dtype=float)
    s = np.asarray(profile.sigma, dtype=float)
    if r.size == 0 or y.shape != r.shape or s.shape != r.shape:
        raise InputError("profile needs r_mm, value, sigma of one length", name="profile")
    rr = np.geomspace(max(r.min(), 1e-4), r.max(), 200)
    curves = predict(fit, model, rr, n_draws=n_draws)
    at_data = predict(fit, model, r, n_draws=n_draws)
    q = np.percentile(curves, [2.5, 16, 50, 84, 97.5], axis=0)
    med_data = np.median(at_data, axis=0)
    jit = float(fit.median[list(fit.param_names).index("jitter")]) if "jitter" in fit.param_names else 0.0
    # the sigma the likelihood's covariance gives each bin: pixel noise, jitter, the model's own Monte Carlo
    # variance and a texture's (value_k^2 K_kk; its correlations between bins are not shown)
    tex = getattr(profile, "texture_rel_cov", None)
    tex_var = 0.0 if tex is None else y**2 * np.maximum(np.diag(np.asarray(tex, dtype=float)), 0.0)
    s_eff = np.sqrt(s**2 + (jit * med_data) ** 2 + _model_var(model, fit, r, profile, med_data) + tex_var)
    fig = figure((6.4, 5.6))
    ax, axr = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    pos = y > 0
    ax.fill_between(rr, q[0], q[4], color="C0", alpha=0.2, lw=0, label="95 %")
    ax.fill_between(rr, q[1], q[3], color="C0", alpha=0.4, lw=0, label="68 %")
    ax.plot(rr, q[2], color="C0", lw=1.2, label=f"{fit.model} median")
    ax.errorbar(r[pos], y[pos], yerr=np.minimum(s[pos], 0.999 * y[pos]), fmt="o", ms=3, color="k", lw=0.8,
                label="data" + ("" if pos.all() else f" ({int((~pos).sum())} bins <= 0 not shown)"))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylabel(f"R(r) [{getattr(profile, 'units', '')}]")
    ax.legend(fontsize=8)
    if title is None:
        ch = getattr(profile, "channel", "")
        title = f"{fit.model}{' ' + ch if ch else ''}: {estimates_text(fit)} (95 %)"
    ax.set_title(title, fontsize=8, wrap=True)
    checks = getattr(fit, "checks", None)
    ok = checks is None or (checks.ok and checks.converged)
    ax.text(0.02, 0.02, checks_text(fit), transform=ax.transAxes, fontsize=6.5, va="bottom", ha="left",
            color="k" if ok else "#a00000", bbox={"boxstyle": "round", "fc": "white", "ec": "0.6" if ok else "#a00000",
                                                  "alpha": 0.9})
    axr.axhline(0, color="0.5", lw=0.8)
    axr.plot(r, (y - med_data) / s_eff, "o", ms=3, color="k")
    axr.set_xlabel("r [mm]")
    axr.set_ylabel("(data - model)/sigma" + (" (texture in sigma)" if tex is not None else ""))
    return fig


def _model_var(model: Any, fit: Any, r: np.ndarray, profile: Any, med_data: np.ndarray) -> np.ndarray:
    """A Monte Carlo model's own variance at the data (as the likelihood adds it), scaled to the data's units;
    0 for analytic models. The residuals are normalized by the same sigma the fit used."""
    if not hasattr(model, "profile_and_variance"):
        return np.zeros_like(r)
    names = list(fit.param_names)
    theta = np.array([fit.median[names.index(n)] for n in model.param_names])
    rsd = getattr(profile, "r_sd_mm", None)
    val, var = model.profile_and_variance(r, None if rsd is None else np.asarray(rsd, dtype=float), theta)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(val > 0, med_data / val, 0.0)
    return np.nan_to_num(var * scale**2)


def corner_figure(fit: Any, *, params: list[str] | None = None, bins: int = 30) -> Any:
    """Corner plot: 1-D histograms on the diagonal, 2-D sample densities below, medians and 68 % marked.

    Parameters
    ----------
    fit : PSFFit.
    params : parameter names to show (default all).
    bins : histogram bins.

    Returns
    -------
    matplotlib Figure with a k x k grid of axes (upper triangle hidden).
    """
    from labrig.analysis.psf_fit import param_unit
    from labrig.numfmt import format_estimate

    names = list(fit.param_names) if params is None else list(params)
    unknown = [n for n in names if n not in fit.param_names]
    if unknown or not names:
        raise InputError(f"unknown parameters {unknown}; the fit has {list(fit.param_names)}", name="params")
    idx = [list(fit.param_names).index(n) for n in names]
    x = fit.chain[:, idx]
    k = len(names)
    fig = figure((2.0 * k + 1, 2.0 * k + 1))
    axes = np.atleast_2d(fig.subplots(k, k, squeeze=False))
    for i in range(k):
        for j in range(k):
            a = axes[i, j]
            if j > i:
                a.set_visible(False)
                continue
            if i == j:
                a.hist(x[:, i], bins=bins, color="C0", histtype="stepfilled", alpha=0.6)
                lo, med, hi = np.percentile(x[:, i], [15.87, 50, 84.13])
                for v, ls in ((lo, ":"), (med, "-"), (hi, ":")):
                    a.axvline(v, color="k", ls=ls, lw=0.8)
                a.set_yticks([])
                a.set_title(f"{names[i]} = {format_estimate(med, lo, hi, unit=param_unit(names[i]))}\n(68 %)",
                            fontsize=7)
            else:
                a.hist2d(x[:, j], x[:, i], bins=bins, cmap="Blues")
            if i == k - 1:
                a.set_xlabel(names[j], fontsize=8)
            if j == 0 and i > 0:
                a.set_ylabel(names[i], fontsize=8)
            a.tick_params(labelsize=6)
    return fig
