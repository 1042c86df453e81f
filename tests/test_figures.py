"""Study figures: what the summary figures show, checked on small synthetic runs tables."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgba
from matplotlib.image import imread
from matplotlib.patches import Rectangle

from tfvs_cli.reports import figures as F
from tfvs_cli.reports.figures import summaries as S

TILT_X = "[0.0697973,0,0.997561]"


def rotation_runs(seed=0, *, methods=("proposed", "ibvs"), axes=("z", TILT_X),
                  angles=(30.0, 60.0, 90.0), scenarios=("near",)) -> pd.DataFrame:
    """An initial-rotation runs table: every run converges except the ones set below."""
    rng = np.random.default_rng(seed)
    rows = []
    for s in scenarios:
        for m in methods:
            for ax in axes:
                for a in angles:
                    rows.append({"scenario": s, "method": m, "rot_axis": ax, "rot_deg": a,
                                 "seed": 0, "status": "converged", "converged": True,
                                 "min_border_distance_px": float(rng.uniform(5, 120)),
                                 "settle_time_s": float(rng.uniform(5, 30)),
                                 "path_length_m": float(rng.uniform(0.2, 0.6)),
                                 "err_T": float(10 ** rng.uniform(-12, -8))})
    return pd.DataFrame(rows)


def fail(runs, status, **where):
    sel = np.ones(len(runs), bool)
    for k, v in where.items():
        sel &= (runs[k] == v).to_numpy()
    runs.loc[sel, ["status", "converged"]] = [status, False]
    if status in F.OUT_OF_VIEW:  # never ran: no metric
        runs.loc[sel, ["min_border_distance_px", "settle_time_s", "path_length_m", "err_T"]] = \
            np.nan
    return runs


# --- axis labels ---------------------------------------------------------------------------


@pytest.mark.parametrize("name, words", [
    ("[0.0698,0,0.998]", "z tilted 4° towards x"),
    (TILT_X, "z tilted 4° towards x"),
    ("[0,0.139195,0.990265]", "z tilted 8° towards y"),
    ("[-0.0698,0,0.998]", "z tilted 4° towards -x"),
    ("[0.998,0.0698,0]", "x tilted 4° towards y"),
    ("[0,0,1]", "z"),
    ("z", "z"),
    ("x", "x"),
])
def test_axis_words(name, words):
    assert F.axis_words(name) == words


def test_axis_words_general_direction_is_spelled_out():
    w = F.axis_words("[0.1,0.1,0.99]")  # tilted 8° from z, halfway between x and y
    assert w.startswith("[") and "z tilted 8.1°" in w and "towards" not in w
    assert F.axis_words("not an axis") == "not an axis"


# --- convergence map -----------------------------------------------------------------------


def test_convergence_map_greys_out_of_view_starts_not_failures(tmp_path):
    runs = rotation_runs()
    fail(runs, "out_of_view", rot_axis=TILT_X, rot_deg=90.0)
    fail(runs, "teach_failed", rot_axis=TILT_X, rot_deg=60.0)  # the old status, same meaning
    fail(runs, "feature_loss", rot_axis="z", rot_deg=90.0, method="ibvs")  # a real failure
    info: dict = {}
    path = F.convergence_map(runs, tmp_path / "map.png", "t", info=info)
    assert path.exists()
    z, tilt = info["panels"]
    grey = np.array(to_rgba(F.OUT_OF_VIEW_COLOR))
    # tilted axis: columns 60 and 90 deg are out of view for both methods, 30 deg converged
    assert (tilt["state"][:, 1:] == "out_of_view").all()
    assert np.allclose(tilt["rgba"][:, 1:], grey)
    assert np.allclose(tilt["rgba"][:, 0], F.RATE_CMAP(1.0))
    assert np.isnan(tilt["rate"][:, 1:]).all()
    # the failure is red, not grey
    i, j = z["methods"].index("ibvs"), z["angles"].index(90.0)
    assert z["state"][i, j] == "run" and z["rate"][i, j] == 0.0
    assert np.allclose(z["rgba"][i, j], F.RATE_CMAP(0.0))
    assert not np.allclose(z["rgba"][i, j], grey)
    assert not np.isclose(z["rgba"][..., :3], grey[:3]).all(axis=-1).any()
    # one hatched rectangle per out-of-view cell, none elsewhere
    hatched = [p for p in tilt["ax"].patches if isinstance(p, Rectangle) and p.get_hatch()]
    assert len(hatched) == 4
    assert not [p for p in z["ax"].patches if isinstance(p, Rectangle) and p.get_hatch()]
    # the legend explains the grey cells, the colour bar the rate
    texts = [t.get_text() for t in info["legend"].get_texts()]
    assert any("out of view" in t and "out_of_view" in t and "teach_failed" in t
               for t in texts)
    assert "success rate" in info["colorbar"].ax.get_ylabel()
    # axes labelled in words, numbers only in cells that ran
    assert "z tilted 4° towards x" in tilt["xlabel"] and "[" not in tilt["xlabel"]
    assert tilt["ax"].get_xlabel() == tilt["xlabel"]
    assert len(tilt["ax"].texts) == 2 and len(z["ax"].texts) == 6
    assert 4.5 <= z["fontsize"] <= 7.5


def test_convergence_map_partial_out_of_view_and_dense_grid(tmp_path):
    runs = rotation_runs(axes=("z",))
    second = runs.assign(seed=1)
    fail(second, "out_of_view", rot_deg=30.0)  # only seed 1 of 30 deg is out of view
    info: dict = {}
    F.convergence_map(pd.concat([runs, second], ignore_index=True), tmp_path / "m.png", "t",
                      info=info)
    (p,) = info["panels"]
    assert (p["state"][:, 0] == "partial").all() and (p["rate"][:, 0] == 1.0).all()
    assert (p["state"][:, 1:] == "run").all()
    # a dense grid: the numbers shrink, then are left out rather than overlap
    sizes = []
    for n in (3, 120, 200):
        dense: dict = {}
        F.convergence_map(rotation_runs(axes=("z",), angles=tuple(np.linspace(1, 179, n))),
                          tmp_path / f"d{n}.png", "t", info=dense)
        sizes.append(dense["panels"][0]["fontsize"])
        if sizes[-1] == 0:
            assert not dense["panels"][0]["ax"].texts
    assert sizes[0] > sizes[1] > sizes[2] == 0.0


# --- sweeps ----------------------------------------------------------------------------------


def noise_runs(levels=(1.0,), methods=("linear", "design", "ibvs"), seeds=5, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for k, m in enumerate(methods):
        for s in levels:
            for sd in range(seeds):
                scale = 10.0 ** (-k)  # spread over two decades
                rows.append({"scenario": "gm", "method": m, "sigma_px": s, "seed": sd,
                             "status": "converged" if sd else "max_iterations",
                             "converged": bool(sd),
                             **{e: float(scale * rng.uniform(0.5, 1.5))
                                for e in ("err_T", "err_R", "err_I")}})
    return pd.DataFrame(rows)


def bars_of(ax):
    return [p for p in ax.patches if isinstance(p, Rectangle) and p.get_height() > 0]


def test_single_level_sweep_draws_grouped_bars(tmp_path):
    runs = noise_runs()
    info: dict = {}
    F.sweep(runs, "sigma_px", ["err_T", "err_R", "err_I"], tmp_path / "s.png", "t",
            series=["method"], info=info)
    assert info["kind"] == "bars"
    *metric_axes, outcome = info["axes"]
    assert len(metric_axes) == 3
    for ax in metric_axes:
        assert len(bars_of(ax)) == 3  # one bar per method
        assert ax.get_yscale() == "log"  # two decades apart
        assert [t.get_text() for t in ax.get_xticklabels()] == ["linear", "design", "ibvs"]
        assert len(ax.lines) >= 3  # error bars and means drawn
    # bar heights are the medians of the completed runs
    med = runs[runs["method"] == "design"]["err_T"].median()
    assert bars_of(metric_axes[0])[1].get_height() == pytest.approx(med)
    assert len({tuple(b.get_facecolor()) for b in bars_of(metric_axes[0])}) == 3
    # outcome bars stack to one per method: converged 4/5 and completed-not-converged 1/5
    tops = {}
    for b in bars_of(outcome):
        x = round(b.get_x() + b.get_width() / 2)
        tops[x] = tops.get(x, 0.0) + b.get_height()
    assert tops == pytest.approx({0: 1.0, 1: 1.0, 2: 1.0})
    assert "σ = 1 px" in info["figure"].get_suptitle()


def test_multi_level_sweep_draws_lines_and_small_spread_stays_linear(tmp_path):
    runs = noise_runs(levels=(0.0, 0.5, 1.0), methods=("a",))
    info: dict = {}
    F.sweep(runs, "sigma_px", ["err_T"], tmp_path / "s.png", "t", series=["method"], info=info)
    assert info["kind"] == "lines"
    assert not bars_of(info["axes"][0])
    assert info["axes"][0].get_yscale() == "linear"  # one method: values within a factor 3


def test_vs_angle_legend_outside_unique_styles_nothing_cut(tmp_path):
    methods = tuple(f"m{k}" for k in range(12))  # more than the 10-colour palette
    runs = rotation_runs(methods=methods, axes=("z", TILT_X, "[0,0.0697973,0.997561]"),
                         scenarios=("near", "far"))
    fail(runs, "out_of_view", rot_axis=TILT_X, rot_deg=90.0)
    info: dict = {}
    path = F.sweep(runs, "rot_deg", ["settle_time_s", "path_length_m", "err_T"],
                   tmp_path / "vs_angle.png", "t", series=["method", "rot_axis"],
                   completed_only=False, rows="scenario", info=info)
    fig, leg = info["figure"], info["legend"]
    assert len(info["axes"]) == 2 * 4  # a row per scenario
    # every series has its own (colour, line style, marker), on the plot as in the styles
    styles = info["styles"]
    assert len(styles) == 36 and len(set(styles.values())) == 36
    ax = info["axes"][0]
    drawn = {(to_rgba(ln.get_color()), ln.get_linestyle(), ln.get_marker()) for ln in ax.lines}
    assert len(drawn) == 36
    assert len({to_rgba(c) for c, _, _ in styles.values()}) == 12  # one colour per method
    # the legend sits right of every axes
    fig.draw_without_rendering()
    r = fig.canvas.get_renderer()
    lb = leg.get_window_extent(r)
    assert all(lb.x0 >= a.get_window_extent(r).x1 for a in info["axes"])
    texts = [t.get_text() for t in leg.get_texts()]
    assert "z tilted 4° towards x" in texts and "z tilted 4° towards y" in texts
    # nothing cut: the saved image is the tight box of everything drawn, legend included
    tight = fig.get_tightbbox(r)
    assert tight.x1 >= leg.get_tightbbox(r).x1 / fig.dpi
    h, w = imread(path).shape[:2]
    assert w == pytest.approx((tight.width + 2 * 0.08) * 110, abs=3)
    assert h == pytest.approx((tight.height + 2 * 0.08) * 110, abs=3)
    # out-of-view starts are not counted as failures in the success rate
    succ = info["axes"][3]
    for ln in succ.lines:
        x, y = ln.get_xdata(), ln.get_ydata()
        if ln.get_linestyle() == styles["m0, z tilted 4° towards x"][1] \
                and ln.get_marker() == styles["m0, z tilted 4° towards x"][2] \
                and to_rgba(ln.get_color()) == to_rgba(styles["m0, z tilted 4° towards x"][0]):
            assert np.isnan(y[list(x).index(90.0)]) and y[0] == 1.0
            break
    else:
        pytest.fail("series m0 on the tilted axis not drawn")


def test_single_factor_series_get_distinct_colours():
    runs = pd.DataFrame({"method": [f"m{k}" for k in range(15)]})
    _, styles, entries = F.series_styles(runs, ["method"])
    assert len({to_rgba(c) for c, _, _ in styles.values()}) == 15
    assert len(entries) == 15 and all(h is not None for h, _ in entries)
    assert len(set(map(tuple, F.palette(60)))) == 60


# --- final errors ----------------------------------------------------------------------------


def coarse_runs(seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for m in ("proposed", "tensor-pose"):
        for sig in (0.0, 0.5):
            for k in range(9):
                base = 1e-6 if sig == 0 else 1e-2
                status = "feature_loss" if (m == "tensor-pose" and k == 8) else "converged"
                rows.append({"scenario": "gm", "method": m, "sigma_px": sig, "seed": 0,
                             "pose_error": "exact" if k == 0 else "coarse",
                             "pose_pattern": "exact" if k == 0 else f"p{k}",
                             "status": status, "converged": status == "converged",
                             "err_T": base * rng.uniform(0.5, 2),
                             "err_R": base * rng.uniform(0.5, 2)})
    return pd.DataFrame(rows)


def test_final_errors_one_row_per_noise_level(tmp_path):
    info: dict = {}
    F.final_errors(coarse_runs(), "pose_error", tmp_path / "f.png", "t", split=["sigma_px"],
                   info=info)
    axes = info["axes"]
    assert len(axes) == 4
    assert [t.split(":")[0] for t in info["titles"]] == ["pixel noise σ = 0 px"] * 2 + \
        ["pixel noise σ = 0.5 px"] * 2
    # same metric, same y axis across the noise rows
    assert axes[0].get_shared_y_axes().joined(axes[0], axes[2])
    assert not axes[0].get_shared_y_axes().joined(axes[0], axes[1])
    # the noise-free row holds only the noise-free runs
    ys = np.concatenate([c.get_offsets()[:, 1] for c in axes[0].collections])
    assert len(ys) == 18 and ys.max() < 1e-4
    texts = [t.get_text() for t in info["legend"].get_texts()]
    assert any("lost a point" in t for t in texts) and "nominal (exact), converged" in texts
    assert not any("other failure" in t for t in texts)  # only the outcomes present


def study(kind, levels, name="s"):
    return SimpleNamespace(kind=kind, level_columns=tuple(levels), name=name,
                           report={"errors_over": "completed"})


def test_make_figures_routes(tmp_path, monkeypatch):
    calls = {}
    for fn in ("grouped_bars", "final_errors", "sweep", "convergence_map"):
        orig = getattr(F, fn)

        def spy(*a, _orig=orig, _fn=fn, **kw):
            calls.setdefault(_fn, []).append(kw)
            return _orig(*a, **kw)
        monkeypatch.setattr(F, fn, spy)
        if hasattr(S, fn):  # sweep calls grouped_bars inside the summaries module
            monkeypatch.setattr(S, fn, spy)
    files = F.make_figures(study("pixel_noise", ["sigma_px"]), noise_runs(), tmp_path)
    assert "grouped_bars" in calls and {f.name for f in files} >= {"errors_vs_sigma.png"}
    F.make_figures(study("coarse_pose", ["pose_error", "sigma_px"]), coarse_runs(), tmp_path)
    assert calls["final_errors"][-1]["split"] == ["sigma_px"]
    runs = rotation_runs(scenarios=("a", "b"))
    files = F.make_figures(study("initial_rotation", ["rot_axis", "rot_deg"]), runs, tmp_path)
    assert calls["sweep"][-1]["rows"] == "scenario"
    assert {f.name for f in files} == {"vs_angle.png", "convergence_map.png"}
