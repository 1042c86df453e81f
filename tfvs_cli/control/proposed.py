"""The paper's adaptive controller: law (35) with the update law (36)."""

from __future__ import annotations

import numpy as np

from tfvs_cli.control import _kernels as _ck
from tfvs_cli.control.base import (
    ControlOutput,
    Diagnostics,
    Observation,
    Task,
    lean_twin,
    visible_points,
)
from tfvs_cli.errors import Degenerate
from tfvs_cli.geometry import skew
from tfvs_cli.tensor import _kernels, error_features
from tfvs_cli.tensor.design import DESIGN_MIN_POINTS, DesignTensorEstimator
from tfvs_cli.tensor.features import TensorNormalizer, _f64
from tfvs_cli.tensor.geodesic import GeodesicRotation
from tfvs_cli.tensor.trifocal import (
    FAST_PATH_TOL,
    LINEAR_MIN_POINTS,
    SEPARATION_TOL,
    LinearTensorEstimator,
)

ESTIMATORS = ("linear", "constrained", "design", "design-gn")
MONITOR_ACTIONS = ("hold", "slow", "stop")
ROTATION_FEATURES = ("paper", "geodesic")
#: Fewest points with a non-zero weight each estimator accepts (partial visibility): the
#: 27-unknown linear system (3) needs 7 points (4 equations each, 26 for the null vector);
#: the 12-unknown design system has rank 2 per point and needs rank 11, so 6 points
#: (design-gn starts from it); tests/test_visibility.py shows the ranks.
MIN_POINTS = {"linear": LINEAR_MIN_POINTS, "constrained": LINEAR_MIN_POINTS,
              "design": DESIGN_MIN_POINTS, "design-gn": DESIGN_MIN_POINTS}


class ProposedController:
    """Trifocal-tensor features with the adaptive law of section 5.

    Each frame: estimate T from (m*, m_c, m_d) (3), normalise (25), form e_T, e_Q and L_Q
    (31), (34), then

    * ``w = -k2 L_Q^+ e_Q``                                    (35)
    * ``v = (-k1 e_T - d̂* [T_bar_(1l)]x w) / ^dR_*(l1)``      (35)
    * ``d̂*  <-  d̂* + dt k3 e_T^T [T_bar_(1l)]x w``            (36), explicit Euler over the
      frame period, applied after the twist is formed.

    Parameters
    ----------
    task : Task
    k1, k2, k3 : float
        Positive gains (1/s).
    d_star_hat0 : float
        Initial estimate of d* (m).
    estimator : {"linear", "constrained", "design", "design-gn"}
        How T_bar is obtained: the paper's linear estimate (3) + (25) (default); the same
        followed by the constrained algebraic step (H&Z Alg. 16.2); the 12-unknown estimate
        with the designed ^dR_*, ^dt_* known; the same refined by Gauss-Newton on the current
        view's reprojection error (:mod:`tfvs_cli.tensor.design`).
        e_T and e_Q are formed from T_bar, Q_bar by (31) in every case.
    feature_filter : float in [0, 1)
        First-order low-pass on T_bar, Q_bar: ``x <- a x + (1 - a) x_new`` (0: none).
    min_conditioning : float
        Degeneracy monitor: when the ratio of the two smallest singular values of the
        estimation system falls below this (about 10-18 in good configurations, 1.3-1.6 in
        degenerate ones), ``on_degenerate`` acts. 0 disables it.
    on_degenerate : {"hold", "slow", "stop"}
        Repeat the last twist, halve it, or stop the run (raises ValueError).
    rotation_feature : {"paper", "geodesic"}
        ``paper``: e_Q of (31) and ``w = -k2 L_Q^+ e_Q`` (35), the default. ``geodesic``
        (not the paper's): ``w = -k2 θu(^dR_c)``, the rotation read off Q_bar
        (:mod:`tfvs_cli.tensor.geodesic`), which turns the camera about a fixed axis; v and
        d̂* follow (35)-(36) unchanged (docs/geodesic_rotation.md).

    Notes
    -----
    Partial visibility (``obs.weights``): each point's equations (linear) or residuals
    (design) are scaled by its weight; at least :data:`MIN_POINTS` of the estimator must have
    a non-zero weight (:class:`~tfvs_cli.errors.TooFewPoints` otherwise).
    """

    name = "proposed"

    def __init__(self, task: Task, *, k1: float = 0.15, k2: float = 0.3, k3: float = 1.0,
                 d_star_hat0: float = 0.4, estimator: str = "linear",
                 feature_filter: float = 0.0, min_conditioning: float = 0.0,
                 on_degenerate: str = "hold", rotation_feature: str = "paper"):
        if min(k1, k2, k3) <= 0:
            raise ValueError("gains k1, k2, k3 must be positive")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}")
        if not 0.0 <= feature_filter < 1.0:
            raise ValueError("feature_filter must be in [0, 1)")
        if on_degenerate not in MONITOR_ACTIONS:
            raise ValueError(f"on_degenerate must be one of {', '.join(MONITOR_ACTIONS)}")
        if rotation_feature not in ROTATION_FEATURES:
            raise ValueError(f"rotation_feature must be one of {', '.join(ROTATION_FEATURES)}")
        self.task = task
        self.k1, self.k2, self.k3 = float(k1), float(k2), float(k3)
        self.d_star_hat0 = float(d_star_hat0)
        self.estimator = estimator
        self.feature_filter = float(feature_filter)
        self.min_conditioning = float(min_conditioning)
        self.on_degenerate = on_degenerate
        self.rotation_feature = rotation_feature
        self.min_points = MIN_POINTS[estimator]
        ref = task.reference
        self._geodesic = GeodesicRotation(ref.d_R_s, ref.d_t_s) \
            if rotation_feature == "geodesic" else None
        if estimator in ("linear", "constrained"):
            self._estimate = LinearTensorEstimator(ref.m_s, task.m_d,
                                                   constrained=estimator == "constrained")
            self._normalize = TensorNormalizer(ref.d_R_s, ref.d_t_s)
        else:
            self._design = DesignTensorEstimator(ref.m_s, task.m_d, ref.d_R_s, ref.d_t_s,
                                                 refine=estimator == "design-gn")
        # step_twist covers the paper's law on the linear estimate; the references as
        # error_features passes them to its kernel
        self._lean = estimator == "linear" and feature_filter == 0.0 \
            and rotation_feature == "paper"
        self._T_bar_d, self._Q_bar_d = _f64(ref.T_bar_d), _f64(ref.Q_bar_d)
        self.reset()

    def reset(self) -> None:
        self.d_star_hat = self.d_star_hat0
        self._filtered = None
        self._last_twist = np.zeros(6)

    def _tensors(self, m_c, weights=None):
        """(T_bar, Q_bar, diagnostics) of the configured estimator; ``weights`` (N,) or None."""
        if self.estimator in ("linear", "constrained"):
            if weights is None:
                T, info = self._estimate(m_c, return_info=True)
            else:
                T, info = self._estimate(m_c, weights=weights, return_info=True)
            T_bar, Q_bar = self._normalize(T)
            return T_bar, Q_bar, {"conditioning": info.conditioning}
        est = self._design(m_c) if weights is None else self._design(m_c, weights=weights)
        return est.T_bar, est.Q_bar, {"conditioning": est.conditioning,
                                      "rms_reprojection": est.rms_reprojection}

    def step(self, obs: Observation) -> ControlOutput:
        ref = self.task.reference
        sel = ref.elements
        m_c, weights = obs.m_c, None
        if obs.weights is not None:
            weights, m_c = visible_points(obs.weights, self.min_points, m_c, self.task.m_d)
        T_bar, Q_bar, quality = self._tensors(m_c, weights)
        if self.feature_filter > 0.0:
            if self._filtered is not None:
                a = self.feature_filter
                T_bar = a * self._filtered[0] + (1.0 - a) * T_bar
                Q_bar = a * self._filtered[1] + (1.0 - a) * Q_bar
            self._filtered = (T_bar, Q_bar)
        e_T, e_Q, L_Q = error_features(T_bar, Q_bar, ref.T_bar_d, ref.Q_bar_d, sel)
        theta_u = None if self._geodesic is None else self._geodesic(Q_bar)[0]
        t_col = T_bar[0][:, sel.l]
        d_hat = self.d_star_hat
        degenerate = quality["conditioning"] < self.min_conditioning
        if degenerate and self.on_degenerate == "stop":
            raise Degenerate(f"degenerate tensor estimate (conditioning "
                             f"{quality['conditioning']:.2f} < {self.min_conditioning:g})")
        law = None
        if degenerate:  # hold or slow: reuse the last command, leave d^* alone
            twist = self._last_twist * (1.0 if self.on_degenerate == "hold" else 0.5)
        elif theta_u is None and (law := _kernels.run(
                _kernels.adaptive_law, e_T, e_Q, L_Q, t_col, float(sel.r), self.k1, self.k2,
                self.k3, d_hat, float(obs.dt))) is not None and law[3] == 0:
            twist, self.d_star_hat = law[0], law[1]  # the compiled twin of the lines below
        else:
            law = None
            if theta_u is None:
                w = -self.k2 * np.linalg.solve(L_Q.T @ L_Q, L_Q.T @ e_Q)  # L_Q^+ e_Q, Prop. 1
            else:  # d/dt θu = L_θu w and L_θu θu = θu: θ decays along the geodesic
                w = -self.k2 * theta_u
            coupling = skew(t_col) @ w  # [T_bar_(1l)]x w
            v = (-self.k1 * e_T - d_hat * coupling) / sel.r
            self.d_star_hat = d_hat + obs.dt * self.k3 * float(e_T @ coupling)
            twist = np.concatenate([v, w])
        self._last_twist = twist
        e_rot = e_Q if theta_u is None else theta_u
        extra = {} if theta_u is None else {"theta_u": theta_u}
        return ControlOutput(
            twist=twist,
            error=law[2] if law is not None else float(np.sqrt(e_T @ e_T + e_rot @ e_rot)),
            diag=Diagnostics(
                e=np.concatenate([e_T, e_rot]),
                e_T=e_T,
                e_Q=e_Q,
                d_star_hat=d_hat,
                T_bar=T_bar,
                T_bar_col=t_col,
                Q_cols=np.concatenate([Q_bar[0][:, sel.l1], Q_bar[1][:, sel.l2]]),
                degenerate=bool(degenerate),
                n_points=len(m_c) if weights is None else int(np.count_nonzero(weights)),
                extra=extra,
                **quality,
            ),
        )

    @lean_twin(step)
    def step_twist(self, k: int, dt: float, m_c, Z_c=None, c_T_d=None):
        """``(twist, error)`` of :meth:`step` without weights, by its kernels (3), (25),
        (31), (35)-(36) called directly; every other case (numpy path, a kernel's status,
        the degeneracy monitor, another estimator or law) through :meth:`step`."""
        if self._lean:
            est, nrm, sel = self._estimate, self._normalize, self.task.reference.elements
            out = _kernels.run(_kernels.linear_estimate, est._xs, est._xd, m_c, est._H1T,
                               est._H3iT, FAST_PATH_TOL, SEPARATION_TOL)
            if out is not None and out[4] == 0 and not (
                    out[2] / max(out[1], 1e-300) < self.min_conditioning):
                tq = _kernels.run(_kernels.normalize, out[0], nrm._S, nrm._w)
                if tq is not None and tq[2] == 0:
                    T_bar = tq[0]
                    f = _kernels.run(_kernels.features, T_bar, tq[1], self._T_bar_d,
                                     self._Q_bar_d, sel.l, sel.l1, sel.l2)
                    law = None if f is None else _kernels.run(
                        _kernels.adaptive_law, f[0], f[1], f[2], T_bar[0][:, sel.l],
                        float(sel.r), self.k1, self.k2, self.k3, self.d_star_hat, float(dt))
                    if law is not None and law[3] == 0:
                        self.d_star_hat = law[1]
                        self._last_twist = law[0]
                        return law[0], law[2]
        u = self.step(Observation(k, dt, m_c, Z_c=Z_c, c_T_d=c_T_d))
        return u.twist, u.error

    @classmethod
    def lockstep(cls, ctls):
        """:meth:`step_twist` of the controllers ``ctls`` over a lockstep batch, one kernel
        call per stage (:class:`_LockstepSteps`), or None unless each takes its lean path."""
        return _LockstepSteps(ctls) if all(c._lean for c in ctls) else None

    def lyapunov(self, out: ControlOutput, d_star: float) -> float:
        """V of (39) at the step that gave ``out``, with the true d* (m); with the geodesic
        feature θu takes the place of e_Q (docs/geodesic_rotation.md)."""
        e_rot = out.diag.extra.get("theta_u", out.diag.e_Q)
        return lyapunov(out.diag.e_T, e_rot, d_star, out.diag.d_star_hat, self.k3)


class _LockstepSteps:
    """:meth:`ProposedController.step_twist` of many controllers: each stage, (3), (25),
    (31) and (35)-(36), one call of its batch kernel (:mod:`tfvs_cli.control._kernels`)
    over the loops that passed the stages before, on the controllers' fixed data stacked
    once; the loops that a stage leaves out (a status, the degeneracy monitor) are for
    :meth:`~ProposedController.step_twist` one by one."""

    def __init__(self, ctls):
        self.ctls = list(ctls)
        est = [c._estimate for c in self.ctls]
        nrm = [c._normalize for c in self.ctls]
        sel = [c.task.reference.elements for c in self.ctls]
        self.xs, self.xd = np.stack([e._xs for e in est]), np.stack([e._xd for e in est])
        self.H1T, self.H3iT = np.stack([e._H1T for e in est]), np.stack([e._H3iT for e in est])
        self.S, self.w = np.stack([n._S for n in nrm]), np.stack([n._w for n in nrm])
        self.T_bar_d = np.stack([c._T_bar_d for c in self.ctls])
        self.Q_bar_d = np.stack([c._Q_bar_d for c in self.ctls])
        self.sel = np.array([[e.l, e.l1, e.l2] for e in sel], dtype=np.int64)
        self.l = np.ascontiguousarray(self.sel[:, 0])
        self.r = np.array([float(e.r) for e in sel])
        self.k1, self.k2, self.k3 = (np.array([getattr(c, g) for c in self.ctls])
                                     for g in ("k1", "k2", "k3"))
        self.min_conditioning = np.array([c.min_conditioning for c in self.ctls])

    def step(self, rows, dt, m_c, Z_c=None):
        """Twists (B, 6), errors (list) and which loops were stepped (list of bool) of the
        controllers ``rows`` (int64, B) at their points ``m_c`` (B, N, 3); ``dt`` (B,), s."""
        B = len(rows)
        twist, err, ok = np.zeros((B, 6)), np.zeros(B), np.zeros(B, dtype=bool)
        T, info, st = np.empty((B, 3, 3, 3)), np.empty((B, 3)), np.ones(B, dtype=np.int64)
        _kernels.run(_ck.linear_estimate_batch, rows, self.xs, self.xd, m_c, self.H1T,
                     self.H3iT, FAST_PATH_TOL, SEPARATION_TOL, T, info, st)
        j = np.flatnonzero(st == 0)
        s_min, s_second = info[j, 0], info[j, 1]
        j = j[~(s_second / np.maximum(s_min, 1e-300) < self.min_conditioning[rows[j]])]
        n = len(j)
        T_bar, Q_bar, st = np.empty((n, 3, 3, 3)), np.empty((n, 3, 3, 3)), np.ones(n, np.int64)
        _kernels.run(_ck.normalize_batch, rows[j], T[j], self.S, self.w, T_bar, Q_bar, st)
        keep = st == 0
        j, T_bar, Q_bar = j[keep], T_bar[keep], Q_bar[keep]
        n, rj = len(j), rows[j]
        e_T, e_Q, L_Q = np.empty((n, 3)), np.empty((n, 6)), np.empty((n, 6, 3))
        _kernels.run(_ck.features_batch, rj, T_bar, Q_bar, self.T_bar_d, self.Q_bar_d,
                     self.sel, e_T, e_Q, L_Q)
        d_hat = np.array([self.ctls[b].d_star_hat for b in rj.tolist()])
        tw, d_new, er, st = np.empty((n, 6)), np.empty(n), np.empty(n), np.ones(n, np.int64)
        _kernels.run(_ck.adaptive_law_batch, rj, e_T, e_Q, L_Q, T_bar, self.l, self.r, self.k1,
                     self.k2, self.k3, d_hat, dt[j], tw, d_new, er, st)
        keep = st == 0
        j, tw = j[keep], tw[keep]
        for b, t, d in zip(rows[j].tolist(), tw, d_new[keep].tolist(), strict=True):
            ctl = self.ctls[b]
            ctl.d_star_hat, ctl._last_twist = d, t
        twist[j], err[j], ok[j] = tw, er[keep], True
        return twist, err.tolist(), ok.tolist()


def lyapunov(e_T, e_Q, d_star: float, d_star_hat: float, k3: float) -> float:
    """V of eq. (39) with the true d* (a diagnostic: d* is unknown to the controller)."""
    e_T = np.asarray(e_T)
    e_Q = np.asarray(e_Q)
    return float(0.5 * d_star * e_T @ e_T + 0.5 * e_Q @ e_Q
                 + (d_star - d_star_hat) ** 2 / (2.0 * k3))
