"""Delay margins of a ``latency`` study: the largest converging gain scale per method and delay,
the first-order-loop bounds beside it, as a table section and as the stability-boundary figure.

The reference is the first-order loop with a measurement d frames old and a zero-order hold,

    x_{k+1} = x_k - g x_{k-d},   g = λ Δt,

whose characteristic polynomial is z^{d+1} - z^d + g. A root crosses the unit circle at
z = e^{iω} when g = z^d (1 - z); its modulus 2 sin(ω/2) and zero phase dω + (ω - π)/2 = 0
give ω = π / (2d + 1), so the loop is stable exactly for

    0 < g < 2 sin(π / (2 (2d + 1)))                                  (:func:`discrete_gain_bound`)

(g < 2 without delay, g < 1 at one frame). The continuous-time loop dx/dt = -λ x(t - τ) with
τ = d Δt is stable for λ τ < π/2, i.e. g < π / (2d) (:func:`continuous_gain_bound`); the
discrete bound is lower, since the hold adds about half a frame of delay: π / (2d + 1) is
the continuous bound at τ = (d + 1/2) Δt and the small-angle form of the discrete one.

A gain scale s multiplies every loop gain (``controller.gain_scale``), so the predicted
largest scale of a method whose largest loop gain is λ is ``discrete_gain_bound(d) / (λ Δt)``.
A method follows it only where its error obeys de/dt = -λ e near the goal; elsewhere its
effective gain is λ times the eigenvalues of its L̂^+ L (not 1), and far from the goal the
field of view, not the linear loop, decides.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from tfvs_cli.reports.figures.style import _figure, _save, palette

#: The delay and gain-scale columns of a ``latency`` study (config.perturbations.Latency).
DELAY, SCALE = "delay_frames", "gain_scale"


def discrete_gain_bound(d: int) -> float:
    """Largest stable g = λ Δt of x_{k+1} = x_k - g x_{k-d} (exclusive): 2 sin(π/(2(2d+1))).

    Parameters
    ----------
    d : int
        Delay, frames (>= 0).
    """
    if d < 0:
        raise ValueError(f"d: expected a delay >= 0 frames, got {d!r}")
    return 2.0 * math.sin(math.pi / (2.0 * (2 * d + 1)))


def continuous_gain_bound(d: int) -> float:
    """λ Δt at the continuous-time margin λ τ = π/2 with τ = d Δt: π / (2d) (inf at d = 0)."""
    if d < 0:
        raise ValueError(f"d: expected a delay >= 0 frames, got {d!r}")
    return math.inf if d == 0 else math.pi / (2.0 * d)


def method_gains(study) -> dict[str, tuple[float, float]]:
    """Per method label: (largest loop gain λ at gain scale 1, 1/s; frame period Δt, s), read
    off the study's resolved run configurations."""
    from tfvs_cli.control.registry import LOOP_GAINS, method_parameters
    from tfvs_cli.studies.spec import expand_runs

    out = {}
    for r in expand_runs(study):
        if r.method in out:
            continue
        # the configured gains before the scale, the controller's defaults where unset
        p = {**method_parameters(r.controller), **r.cfg.controller.params.of(r.controller)}
        lam = max(float(p[g]) for g in LOOP_GAINS[r.controller])
        out[r.method] = (lam, 1.0 / r.cfg.camera.rate_hz)
    return out


def loop_rates(cfg, method: str, h: float = 1e-6) -> np.ndarray:
    """Eigenvalues μ (1/s) of the method's closed loop linearised at the desired pose: the
    twist's Jacobian -A = ∂(v, ω)/∂ξ for a camera at ^wT_d exp(ξ), noise-free, at gain
    scale 1, so that near the goal dξ/dt = -A ξ. The first-order loop has μ = λ; a method
    has λ times the eigenvalues of its L̂^+ L (e.g. k1/d* for the proposed translation).

    Parameters
    ----------
    cfg : ScenarioConfig
        The run's scenario (its gain scale is ignored).
    method : str
        Registry name.
    h : float
        Central-difference step of ξ (m, rad).

    Returns
    -------
    ndarray, shape (6,)
        The eigenvalues of A, sorted by real part (complex in general).
    """
    from tfvs_cli.control.base import Observation
    from tfvs_cli.control.registry import make_controller
    from tfvs_cli.geometry import pixels_to_normalized, se3_exp, se3_inverse
    from tfvs_cli.pipeline.record import teach
    from tfvs_cli.pipeline.reference import compute_reference
    from tfvs_cli.pipeline.servo import build_task
    from tfvs_cli.world.scenario import view_of

    ds, _ = teach(cfg)
    task = build_task(ds, compute_reference(ds))
    scn = ds.scenario
    K_inv = np.linalg.inv(scn.K_used)
    params = cfg.controller.params.of(method)

    def twist(xi):
        ctl = make_controller(method, task, params)  # fresh: d̂* at its initial value
        w_T_c = scn.w_T_d @ se3_exp(xi)
        uv, Z = view_of(scn, w_T_c)
        return ctl.step(Observation(0, scn.dt, pixels_to_normalized(uv, K_inv), Z_c=Z,
                                    c_T_d=se3_inverse(w_T_c) @ scn.w_T_d)).twist

    A = -np.column_stack([(twist(h * e) - twist(-h * e)) / (2 * h) for e in np.eye(6)])
    mu = np.linalg.eigvals(A)
    return mu[np.argsort(mu.real)]


def study_loop_rates(study) -> dict[tuple[str, str], float]:
    """Per (scenario, method label): the largest real part of :func:`loop_rates`, 1/s."""
    from tfvs_cli.studies.spec import expand_runs

    out = {}
    for r in expand_runs(study):
        if (r.scenario, r.method) not in out:
            out[(r.scenario, r.method)] = float(loop_rates(r.cfg, r.controller).real.max())
    return out


def margins(runs: pd.DataFrame, gains: dict, rates: dict | None = None) -> pd.DataFrame:
    """The delay margin of each (scenario, method, delay): one row each.

    ``s_max`` is the largest scale of the grid such that every scale up to it converged
    (status ``converged``: the success thresholds met within the horizon, no point lost, no
    plant limit); ``s_fail`` the next scale of the grid and ``fail_status`` its status;
    ``converged_above`` counts converging scales above ``s_fail`` (a non-monotone boundary).
    ``err_T``, ``err_R``, ``iterations`` are those of the run at ``s_max``. ``s_discrete`` and
    ``s_continuous`` are the first-order predictions for the method's largest loop gain;
    ``ratio`` = s_max / s_discrete. With ``rates`` (:func:`study_loop_rates`), ``mu`` is the
    linearised loop's largest rate and ``s_linear`` = discrete_gain_bound(d) / (μ Δt), the
    first-order bound applied to the method's own loop. NaN where not even the smallest
    scale converged.
    """
    rows = []
    for (scn, method, d), g in runs.groupby(["scenario", "method", DELAY], sort=False):
        g = g.sort_values(SCALE)
        ok = g["converged"].astype(bool).to_numpy()
        n_ok = len(ok) if ok.all() else int(np.argmin(ok))
        lam, dt = gains[method]
        row = {"scenario": scn, "method": method, DELAY: int(d),
               "s_max": float("nan"), "s_fail": float("nan"), "fail_status": "",
               "converged_above": 0, "err_T": float("nan"), "err_R": float("nan"),
               "iterations": float("nan"),
               "s_discrete": discrete_gain_bound(int(d)) / (lam * dt),
               "s_continuous": continuous_gain_bound(int(d)) / (lam * dt)}
        if n_ok:
            best = g.iloc[n_ok - 1]
            row.update(s_max=float(best[SCALE]), err_T=float(best["err_T"]),
                       err_R=float(best["err_R"]), iterations=int(best["iterations"]))
        if n_ok < len(g):
            row.update(s_fail=float(g.iloc[n_ok][SCALE]), fail_status=g.iloc[n_ok]["status"],
                       converged_above=int(ok[n_ok + 1:].sum()))
        row["ratio"] = row["s_max"] / row["s_discrete"]
        if rates is not None:
            mu = rates[(scn, method)]
            row.update(mu=mu, s_linear=discrete_gain_bound(int(d)) / (mu * dt))
        rows.append(row)
    return pd.DataFrame(rows)


def _g(x: float) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else (
        "inf" if math.isinf(x) else f"{x:.3g}")


def margin_lines(study, runs: pd.DataFrame) -> list[str]:
    """The ``table.md`` section of a latency study: the definition, then per scenario the
    largest converging gain scale and its final errors per method and delay."""
    gains = method_gains(study)
    rates = study_loop_rates(study)
    m = margins(runs, gains, rates)
    scales = sorted(runs[SCALE].unique())
    lams = ", ".join(f"{k} {lam:g}" for k, (lam, _) in gains.items())
    dt = next(iter(gains.values()))[1]
    lat = study.perturbations[0]
    lines = [
        "## Delay margins", "",
        f"Latency: the command at frame k uses the measurement of frame k - d (d = "
        f"{', '.join(str(d) for d in lat.frames)} frames"
        + (f", plus a jitter drawn per frame in 0..{lat.jitter_frames}, never older than a "
           "measurement already used" if lat.jitter_frames else ", no jitter")
        + "); before frame d the first servo measurement is used.",
        f"Gain scales swept: {', '.join(_g(s) for s in scales)} (every loop gain of the method "
        "times the scale, `controller.gain_scale`). A run *converges* when it ends "
        "`converged` (the success thresholds of the Protocol met within the horizon; a lost "
        "point or a plant limit fails). `s_max` is the largest scale up to which every "
        "scale of the grid converges, `s_fail` the next one (the boundary lies between) with "
        "its status; `above` counts converging scales beyond `s_fail`. err_T (m), err_R (rad) "
        "and the frames run are those of the run at `s_max`. The first-order loop "
        "x_{k+1} = x_k - g x_{k-d} is stable for g = λΔt < 2 sin(π/(2(2d+1))) "
        f"(`s_disc` = that / (λΔt)); the continuous λτ < π/2 with τ = dΔt gives `s_cont`. "
        f"λ is each method's largest loop gain at scale 1 ({lams} 1/s), Δt = {dt:.4g} s; "
        "`ratio` = s_max / s_disc. `μ` (1/s) is the largest rate of the method's own loop "
        "linearised at the goal (eigenvalues of -∂(v, ω)/∂ξ at scale 1, by central "
        "differences; λ for a first-order loop) and `s_lin` = 2 sin(π/(2(2d+1))) / (μΔt), "
        "the same bound applied to it.", ""]
    for scn, g in m.groupby("scenario", sort=False):
        piv = g.pivot(index="method", columns=DELAY, values="s_max")
        piv = piv.reindex(list(dict.fromkeys(g["method"])))
        tab = pd.DataFrame({"method": piv.index})
        for d in piv.columns:
            tab[f"d={d}"] = [_g(x) for x in piv[d]]
        first = g.drop_duplicates(DELAY)
        pred = {"method": "first order, discrete"}
        pred.update({f"d={d}": _g(s) for d, s in zip(first[DELAY], first["s_discrete"],
                                                      strict=True)})
        cont = {"method": "first order, continuous"}
        cont.update({f"d={d}": _g(s) for d, s in zip(first[DELAY], first["s_continuous"],
                                                     strict=True)})
        lin = []
        for meth, gm in g.groupby("method", sort=False):
            row = {"method": f"{meth}: s_lin (μ = {_g(gm['mu'].iloc[0])}/s)"}
            row.update({f"d={d}": _g(s) for d, s in zip(gm[DELAY], gm["s_linear"],
                                                        strict=True)})
            lin.append(row)
        tab = pd.concat([tab, pd.DataFrame([pred, cont] + lin)], ignore_index=True)
        lines += [f"### `{scn}`: s_max by delay (frames)", "",
                  tab.to_markdown(index=False, disable_numparse=True), ""]
        full = pd.DataFrame({
            "method": g["method"], "d": g[DELAY].astype(int),
            "s_max": g["s_max"].map(_g), "s_fail": g["s_fail"].map(_g),
            "fail status": g["fail_status"], "above": g["converged_above"].astype(int),
            "err_T": g["err_T"].map(_g), "err_R": g["err_R"].map(_g),
            "frames": g["iterations"].map(_g), "s_disc": g["s_discrete"].map(_g),
            "s_cont": g["s_continuous"].map(_g), "ratio": g["ratio"].map(_g),
            "μ": g["mu"].map(_g), "s_lin": g["s_linear"].map(_g),
            "s_max/s_lin": (g["s_max"] / g["s_linear"]).map(_g)})
        lines += [f"### `{scn}`: margins and final errors", "",
                  full.to_markdown(index=False, disable_numparse=True), ""]
    return lines


def stability_boundary(study, runs: pd.DataFrame, path: Path, title: str, *,
                       info: dict | None = None) -> Path:
    """Gain scale (log) against delay, one panel per scenario: per method the largest
    converging scale (markers, line) and the bar up to the first failing one (the boundary
    lies on it); the first-order predictions for λ = the methods' largest loop gain (black:
    discrete, exact; dashed: continuous λτ < π/2) and, dotted per method, the discrete bound
    for the rate μ of the method's own linearised loop. ``info`` gets the data drawn."""
    gains = method_gains(study)
    m = margins(runs, gains, study_loop_rates(study))
    scenarios = list(dict.fromkeys(m["scenario"]))
    methods = list(dict.fromkeys(m["method"]))
    colours = palette(len(methods))
    fig = _figure(5.2 * len(scenarios) + 1.8, 4.2)
    delays = sorted(m[DELAY].unique())
    lam_dt = {(lam, dt) for lam, dt in gains.values()}
    drawn = {}
    for p, scn in enumerate(scenarios):
        ax = fig.add_subplot(1, len(scenarios), p + 1)
        for j, meth in enumerate(methods):
            g = m[(m["scenario"] == scn) & (m["method"] == meth)].sort_values(DELAY)
            x = g[DELAY].to_numpy(float) + 0.07 * (j - (len(methods) - 1) / 2)
            ax.plot(x, g["s_max"], "-o", color=colours[j], ms=5, lw=1.4,
                    label=meth if p == 0 else None)
            lo, hi = g["s_max"].to_numpy(float), g["s_fail"].to_numpy(float)
            has = np.isfinite(lo) & np.isfinite(hi)
            ax.vlines(x[has], lo[has], hi[has], color=colours[j], lw=2.5, alpha=0.35)
            ax.plot(x[np.isfinite(hi)], hi[np.isfinite(hi)], "x", color=colours[j], ms=5)
            ax.plot(x, g["s_linear"], ":", marker="_", color=colours[j], ms=9, lw=1.0)
            drawn[(scn, meth)] = {"delay": g[DELAY].tolist(), "s_max": lo.tolist(),
                                  "s_fail": hi.tolist(), "s_linear": g["s_linear"].tolist()}
        dd = np.array(delays, float)
        for k, (lam, dt) in enumerate(sorted(lam_dt)):
            lab = f"first order, λ = {lam:g}/s"
            disc = [discrete_gain_bound(int(d)) / (lam * dt) for d in dd]
            ax.plot(dd, disc, "-", color="black", lw=2.0 - 0.6 * k,
                    label=f"{lab}: discrete, 2 sin(π/(2(2d+1)))" if p == 0 else None)
            pos = dd > 0
            cont = [continuous_gain_bound(int(d)) / (lam * dt) for d in dd[pos]]
            ax.plot(dd[pos], cont, "--", color="black", lw=1.4 - 0.4 * k,
                    label=f"{lab}: continuous, λτ < π/2" if p == 0 else None)
            drawn[("first_order", lam)] = {"discrete": disc, "continuous": cont}
        ax.set_yscale("log", base=2)
        ax.set_xticks(delays)
        ax.set_xlabel("measurement delay (frames)")
        ax.set_ylabel("largest converging gain scale")
        ax.set_title(scn, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    ax.plot([], [], ":", marker="_", color="grey", ms=9,
            label="each method's linearised loop:\n2 sin(π/(2(2d+1))) / (μ Δt)")
    fig.legend(loc="outside right center", fontsize=8,
               title="o: largest converging scale\nx: first failing scale", title_fontsize=8)
    fig.suptitle(title, fontsize=11)
    if info is not None:
        info.update(figure=fig, drawn=drawn, margins=m)
    return _save(fig, path)
