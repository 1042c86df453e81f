"""The lockstep engine (tfvs_cli/pipeline/lockstep.py): every loop of a batch gets the record
of its single run bit for bit, whatever the others do; the batched stages (world/batch.py)
are the geometry's formulas and do not depend on the batch size."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import TOL, load_scenario, servo_run

from tfvs_cli.errors import Degenerate, FeatureLost, TfvsError
from tfvs_cli.geometry import se3_exp, se3_inverse, so3_exp
from tfvs_cli.studies.runner import StudyRunError, batches, execute_batch, execute_run
from tfvs_cli.studies.spec import RunSpec
from tfvs_cli.world import batch
from tfvs_cli.world.scenario import build_scenario, view_of

#: Every method, the proposed one with each of its estimators, the homography with both.
CASES = [("proposed", {}), *[("proposed", {"controller.params.proposed.estimator": e})
                             for e in ("constrained", "design", "design-gn")],
         ("homography", {"controller.params.homography.estimator": "dlt"}),
         ("homography", {}), ("tensor-all", {}), ("tensor-pose", {}), ("2.5d", {}),
         ("ibvs", {}), ("pbvs", {})]

#: The loops of one batch: (seed, overrides). Different noise, frame budgets and stop rules,
#: and a border margin of 52 px: the initial view passes it (57.8 px), tensor-pose on seed 4
#: comes to 51.0 px at frame 19 and loses a point.
LOOPS = [(0, {"measurement.pixel_noise_std": 0.0, "stop.max_iterations": 25}),
         (1, {"measurement.pixel_noise_std": 1.0, "stop.max_iterations": 70}),
         (2, {"measurement.pixel_noise_std": 2.0, "stop.max_iterations": 70,
              "stop.stall_frames": 4}),
         (3, {"measurement.pixel_noise_std": 1.0, "stop.max_iterations": 70,
              "stop.error_tol": 0.05}),
         (4, {"measurement.pixel_noise_std": 1.0, "stop.max_iterations": 70,
              "measurement.min_border_px": 52.0}),
         (5, {"measurement.pixel_noise_std": 0.5, "stop.max_iterations": 70})]


def spec(method: str, params: dict, seed: int, overrides: dict, i: int) -> RunSpec:
    cfg = load_scenario("general_motion", {"seed": seed, "stop.error_tol": 0.0, **params,
                                           **overrides})
    return RunSpec(f"run{i}", "t", "general_motion", method, method, seed, {}, cfg, None,
                   True, None)


def same_record(a: dict, b: dict) -> list[str]:
    """Keys whose values differ (``wall_s`` aside; NaN equals NaN)."""
    def eq(x, y):
        return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x)
                          and math.isnan(y))
    assert a.keys() == b.keys()
    return [k for k in a if k != "wall_s" and not eq(a[k], b[k])]


def chaotic(monkeypatch, method: str) -> None:
    """Make the method's controller end some loops mid-run (Degenerate or FeatureLost), at
    frames picked by the low bits of its first measured point: the same frames in a single
    run and in a batch, since both see the same bits."""
    from tfvs_cli.control.registry import _CLASSES

    cls = _CLASSES[method]
    step = cls.step

    def chaotic_step(self, obs):
        u = step(self, obs)
        bits = int(np.asarray(obs.m_c[0, 0], dtype=float).view(np.int64)) % 37
        if obs.k >= 3 and bits == 0:
            raise Degenerate("test: chaotic degenerate frame")
        if obs.k >= 3 and bits == 1:
            raise FeatureLost("test: chaotic feature loss")
        return u

    monkeypatch.setattr(cls, "step", chaotic_step)


def _assert_each_loop_is_its_single_run(specs) -> list[dict]:
    """execute_batch(specs) gives every loop execute_run's record and kept trajectory, bit
    for bit; returns the single runs' results."""
    alone = [execute_run(s) for s in specs]
    together = execute_batch(specs)
    for s, a, b in zip(specs, alone, together, strict=True):
        assert same_record(a["record"], b["record"]) == [], s.run_id
        for key, val in a["trajectory"].items():
            np.testing.assert_array_equal(val, b["trajectory"][key], err_msg=key)
    return alone


@pytest.mark.parametrize(("method", "params"), CASES,
                         ids=[m + "".join(f"-{v}" for v in p.values()) for m, p in CASES])
def test_a_batch_gives_every_loop_its_single_run_record(method, params, monkeypatch):
    """Mixed outcomes in one batch (iteration limit, stalled, converged, feature loss from
    the border margin or the controller, degenerate): each loop's record and kept
    trajectory equal execute_run's alone, bit for bit."""
    chaotic(monkeypatch, method)
    specs = [spec(method, params, seed, ov, i) for i, (seed, ov) in enumerate(LOOPS)]
    alone = _assert_each_loop_is_its_single_run(specs)
    statuses = [r["record"]["status"] for r in alone]
    iterations = [r["record"]["iterations"] for r in alone]
    # the batch really was mixed: loops left it at different frames, for different reasons
    assert len(set(statuses)) >= 2 and len(set(iterations)) >= 4, (statuses, iterations)


@pytest.mark.parametrize(("method", "params"), CASES,
                         ids=[m + "".join(f"-{v}" for v in p.values()) for m, p in CASES])
def test_a_batch_on_the_lean_steps_gives_every_loop_its_single_run_record(method, params):
    """With the controllers' own ``step`` the engine steps them by their lean twins
    (control.base.twist_step): each loop's record and kept trajectory still equal
    execute_run's alone, bit for bit."""
    specs = [spec(method, params, seed, ov, i) for i, (seed, ov) in enumerate(LOOPS)]
    _assert_each_loop_is_its_single_run(specs)


#: The controllers with a lean twin ``step_twist`` of their ``step``.
LEAN = ("proposed", "tensor-pose", "2.5d", "ibvs")


def outcome(fn):
    """``(fn(), None)``, or ``(None, (type, message))`` of the run outcome it raised."""
    try:
        return fn(), None
    except TfvsError as exc:
        return None, (type(exc), str(exc))


@pytest.mark.parametrize("method", LEAN)
def test_the_lean_step_is_the_step(method):
    """``step_twist`` gives ``step``'s twist and error and the same state, bit for bit,
    frame by frame along a noisy loop: with the kernels' fast paths, on a frame whose
    points all coincide (a kernel's status or a degenerate outcome: step's own fallback,
    the same outcome raised) and with a kernel's numpy fallback after it."""
    from tfvs_cli.control.base import Observation, twist_step
    from tfvs_cli.pipeline.servo import new_controller

    ds, ref, res = servo_run("general_motion", {"seed": 3, "measurement.pixel_noise_std": 1.0,
                                                "stop.max_iterations": 40,
                                                "stop.error_tol": 0.0}, method=method)
    scn = ds.scenario
    a, b = new_controller(ds, ref, method), new_controller(ds, ref, method)
    lean = twist_step(b)
    assert lean == b.step_twist
    traj = res.trajectory
    n = len(traj["error"])
    _, Z = batch.project(traj["w_T_c"], np.repeat(scn.points_w[None], n, 0),
                         np.repeat(scn.camera.K[None], n, 0))
    m = batch.normalize(traj["uv_meas"], np.repeat(np.linalg.inv(scn.K_used)[None], n, 0))
    m[20] = m[20, :1]  # every point at the first one's image
    raised = 0
    for k in range(n):
        u, exc_a = outcome(lambda: a.step(Observation(k, scn.dt, m[k], Z_c=Z[k])))  # noqa: B023
        got, exc_b = outcome(lambda: lean(k, scn.dt, m[k], Z[k], None))  # noqa: B023
        assert exc_a == exc_b, k
        raised += exc_a is not None
        if exc_a is None:
            np.testing.assert_array_equal(u.twist, got[0], err_msg=f"frame {k}")
            assert u.error == got[1], k
        assert same_state(a, b), k
    assert raised <= 1


@pytest.mark.parametrize("method", ("proposed", "tensor-pose", "ibvs"))
def test_a_stage_by_stage_batch_step_is_the_lean_step(method):
    """The batch form of step_twist (the class's ``lockstep``, one kernel call per stage over
    the loops) gives each loop step_twist's twist, error and state, bit for bit, along three
    noisy loops; a loop whose points all coincide, one of them behind the camera, is left
    out (for step_twist alone) and the others are stepped."""
    pytest.importorskip("numba")
    from tfvs_cli.pipeline.servo import new_controller

    runs = [servo_run("general_motion", {"seed": seed, "measurement.pixel_noise_std": 1.0,
                                         "stop.max_iterations": 30, "stop.error_tol": 0.0},
                      method=method) for seed in (1, 2, 3)]
    alone = [new_controller(ds, ref, method) for ds, ref, _ in runs]
    together = [new_controller(ds, ref, method) for ds, ref, _ in runs]
    stepper = type(together[0]).lockstep(together)
    assert stepper is not None
    m, Z = [], []
    for ds, _, res in runs:
        scn, traj = ds.scenario, res.trajectory
        n = len(traj["error"])
        Z.append(batch.project(traj["w_T_c"], np.repeat(scn.points_w[None], n, 0),
                               np.repeat(scn.camera.K[None], n, 0))[1])
        m.append(batch.normalize(traj["uv_meas"],
                                 np.repeat(np.linalg.inv(scn.K_used)[None], n, 0)))
    dt = runs[0][0].scenario.dt
    rows = np.arange(3, dtype=np.int64)
    stepped = 0
    for k in range(min(len(x) for x in m)):
        m_k, Z_k = np.stack([x[k] for x in m]), np.stack([x[k] for x in Z])
        if k == 12:
            m_k[1] = m_k[1, :1]  # every point of loop 1 at its first one's image
            Z_k[1, 0] = -1.0  # and one behind the camera (IBVS)
        twist, error, ok = stepper.step(rows, np.full(3, dt), m_k, Z_k)
        for b in range(3):
            if k == 12 and b == 1:
                assert not ok[b]
            if not ok[b]:  # left out: stepped alone, as the engine does
                outcome(lambda: together[b].step_twist(k, dt, m_k[b], Z_k[b], None))  # noqa: B023
            got, exc = outcome(lambda: alone[b].step_twist(k, dt, m_k[b], Z_k[b], None))  # noqa: B023
            if ok[b]:
                stepped += 1
                assert exc is None
                np.testing.assert_array_equal(twist[b], got[0], err_msg=f"frame {k}")
                assert error[b] == got[1], k
            assert same_state(alone[b], together[b]), (k, b)
    assert stepped >= 3 * 25


def same_state(a, b) -> bool:
    """The controllers' state that a step updates: d̂*, the last twist, tracked scales."""
    keys = ("d_star_hat", "_last_twist")
    sa = [getattr(a, key, None) for key in keys]
    sb = [getattr(b, key, None) for key in keys]
    est_a, est_b = getattr(a, "_estimate", None), getattr(b, "_estimate", None)
    sa.append(getattr(est_a, "_scales", None))
    sb.append(getattr(est_b, "_scales", None))
    return all(np.array_equal(x, y) if x is not None else y is None
               for x, y in zip(sa, sb, strict=True))


def test_lockstep_covers_feature_loss_at_the_border():
    """The vectorised visibility test stops a loop with check_visible's own message."""
    specs = [spec("tensor-pose", {}, seed, ov, i) for i, (seed, ov) in enumerate(LOOPS)]
    alone, together = execute_run(specs[4]), execute_batch(specs)[4]
    assert alone["record"]["status"] == "feature_loss"
    assert "left the image" in alone["record"]["message"]
    assert same_record(alone["record"], together["record"]) == []


def test_ineligible_runs_go_the_old_way():
    """Partial visibility is not covered: the run goes through run_servo, same record."""
    ov = {"measurement.partial_visibility": {"enabled": True}, "stop.max_iterations": 20,
          "measurement.pixel_noise_std": 1.0}
    specs = [spec("proposed", {}, 0, ov, 0), spec("proposed", {}, 1, LOOPS[1][1], 1)]
    from tfvs_cli.pipeline.lockstep import eligible
    from tfvs_cli.pipeline.record import teach

    assert not eligible(teach(specs[0].cfg)[0])
    for a, b in zip([execute_run(s) for s in specs], execute_batch(specs), strict=True):
        assert same_record(a["record"], b["record"]) == []


def test_a_bug_in_a_batch_names_its_run(monkeypatch):
    from tfvs_cli.control.ibvs import IBVSController

    step = IBVSController.step

    def broken_step(self, obs):
        if obs.k == 5 and self.k < 0.25:  # only the second loop (the default k is 0.3)
            return np.zeros(6) @ np.zeros(5)
        return step(self, obs)

    monkeypatch.setattr(IBVSController, "step", broken_step)
    specs = [spec("ibvs", {}, 0, {}, 0),
             spec("ibvs", {"controller.params.ibvs.k": 0.2}, 1, {}, 1)]
    assert "k" not in specs[0].cfg.controller.of("ibvs")  # the default, 0.3
    with pytest.raises(StudyRunError, match=r"run run1 \(general_motion, ibvs, seed 1\): "
                                            "ValueError"):
        execute_batch(specs)


def test_batches_group_one_method_and_spread_over_workers():
    specs = [spec(m, {}, s, {}, 10 * j + s) for j, m in enumerate(("ibvs", "pbvs"))
             for s in range(5)]
    got = batches(specs, workers=2, max_size=64)
    assert [len(b) for b in got] == [3, 2, 3, 2]  # <= 10 / (2 x 2) rounded up, even sizes
    assert all(len({s.method for s in b}) == 1 for b in got)
    assert [s for b in got for s in b] == specs  # every run once, in order


# --- the batched stages ---------------------------------------------------------------------


def random_poses(rng, B):
    T = np.zeros((B, 4, 4))
    for b in range(B):
        T[b, :3, :3] = so3_exp(rng.normal(0.0, 1.0, 3))
        T[b, :3, 3] = rng.normal(0.0, 0.3, 3) + [0.0, 0.0, -1.0]
        T[b, 3, 3] = 1.0
    return T


def test_stages_are_the_geometry_formulas():
    rng = np.random.default_rng(7)
    scn = build_scenario(load_scenario("general_motion"))
    B = 5
    T = random_poses(rng, B)
    twist = rng.normal(0.0, 0.5, (B, 6))
    twist[0, 3:] = 1e-9  # the small-angle branch
    moved = batch.integrate_free(T, twist, np.full(B, 0.04))
    uv, Z = batch.project(T, np.repeat(scn.points_w[None], B, 0),
                          np.repeat(scn.camera.K[None], B, 0))
    m = batch.normalize(uv, np.repeat(scn.camera.K_inv[None], B, 0))
    c_T_d = batch.relative_poses(T, np.repeat(scn.w_T_d[None], B, 0))
    for b in range(B):
        np.testing.assert_allclose(moved[b], T[b] @ se3_exp(0.04 * twist[b]), rtol=0,
                                   atol=TOL["residual"])
        uv_b, Z_b = view_of(scn, T[b])
        np.testing.assert_allclose(uv[b], uv_b, rtol=TOL["residual"], atol=0)
        np.testing.assert_allclose(Z[b], Z_b, rtol=0, atol=TOL["residual"])
        np.testing.assert_allclose(m[b], scn.camera.pixels_to_normalized(uv_b), rtol=0,
                                   atol=TOL["residual"])
        np.testing.assert_allclose(c_T_d[b], se3_inverse(T[b]) @ scn.w_T_d, rtol=0,
                                   atol=TOL["residual"])
    d = batch.translation_steps(T, moved)
    np.testing.assert_allclose(d, np.linalg.norm(moved[:, :3, 3] - T[:, :3, 3], axis=1),
                               rtol=TOL["residual"])
    np.testing.assert_array_equal(batch.border_distance(uv, scn.camera.width,
                                                        scn.camera.height)[2],
                                  scn.camera.border_distance(uv[2]))


def test_stages_do_not_depend_on_the_batch_size():
    """Each loop of a batch of 64 gets the bits of the same loop alone (B = 1)."""
    rng = np.random.default_rng(11)
    scn = build_scenario(load_scenario("general_motion"))
    B = 64
    T = random_poses(rng, B)
    twist = rng.normal(0.0, 0.5, (B, 6))
    dt = np.full(B, 1 / 30)
    P, K = np.repeat(scn.points_w[None], B, 0), np.repeat(scn.camera.K[None], B, 0)
    K_inv, w_T_d = np.repeat(scn.camera.K_inv[None], B, 0), np.repeat(scn.w_T_d[None], B, 0)
    full = (batch.integrate_free(T, twist, dt), *batch.project(T, P, K),
            batch.relative_poses(T, w_T_d))
    m = batch.normalize(full[1], K_inv)
    for b in (0, 17, 63):
        one = (batch.integrate_free(T[b:b + 1], twist[b:b + 1], dt[b:b + 1]),
               *batch.project(T[b:b + 1], P[b:b + 1], K[b:b + 1]),
               batch.relative_poses(T[b:b + 1], w_T_d[b:b + 1]))
        for x, y in zip(full, one, strict=True):
            np.testing.assert_array_equal(x[b], y[0])
        np.testing.assert_array_equal(m[b], batch.normalize(full[1][b:b + 1], K_inv[:1])[0])
