"""Every sensor ``make_sensor`` can return follows the ``Sensor`` protocol of
tfvs_cli/world/sensors.py: its methods, accuracy at teach time and over a few servo frames,
bit-for-bit seeding, and OutOfView when the target is not in view.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tfvs_cli.config.scenario import load_config, with_overrides
from tfvs_cli.errors import FeatureLost, OutOfView
from tfvs_cli.geometry import make_T, se3_exp, so3_exp
from tfvs_cli.world import sensors as sensors_mod
from tfvs_cli.world.scenario import build_scenario, view_of
from tfvs_cli.world.seeding import STREAM_RECORD, STREAM_SERVO, rng_for
from tfvs_cli.world.sensors import Measurement, Sensor, make_sensor

SCENARIOS = Path(__file__).resolve().parents[1] / "configs/scenarios"
#: Camera twist of the servo frames (camera frame, m/s and rad/s), small enough for tracking.
TWIST = np.array([0.02, -0.01, 0.015, 0.03, -0.02, 0.025])
N_FRAMES = 3


@dataclass(frozen=True)
class Case:
    """One sensor: how to configure it, how to turn its noise on, its pixel tolerances."""

    cls: type
    scenario: str
    overrides: dict
    noise: dict  # overrides that turn the sensor's random draws on
    teach_tol: float  # px, |uv - true projection| at F_d and F_i, noise-free
    track_tol: float  # px, the same over the servo frames


#: Tolerances (px) against measurements on the shipped scenarios, noise-free: points are
#: exact; rendered dots are located to 0.011 px at F_d, 0.025 px at F_i and 0.025 px over the
#: N_FRAMES servo frames (0.013, 0.037, 0.028 px with sensor noise 2); KLT corners are
#: taught at 0 px (refined by KLT on the very image they were projected into, so they stay
#: put) and tracked to 0.13 px over the N_FRAMES frames.
CASES = {
    "PointSensor": Case(sensors_mod.PointSensor, "general_motion.yaml", {},
                   {"measurement.pixel_noise_std": 1.0}, 0.0, 0.0),
    "ImageSensor": Case(sensors_mod.ImageSensor, "general_motion.yaml",
                       {"camera.mode": "image"}, {"camera.sensor_noise_std": 2.0}, 0.1, 0.1),
    "TexturedSensor": Case(sensors_mod.TexturedSensor, "textured_general_motion.yaml", {},
                         {"camera.sensor_noise_std": 2.0}, 0.5, 0.5),
}


def sensor_classes() -> set[type]:
    """The concrete sensors of tfvs_cli.world.sensors: public classes with the protocol's
    methods (the shared base ``_RenderedSensor`` is private)."""
    out = set()
    for name, obj in vars(sensors_mod).items():
        if (inspect.isclass(obj) and obj.__module__ == sensors_mod.__name__
                and not name.startswith("_") and obj is not Sensor
                and all(callable(getattr(obj, m, None)) for m in ("teach", "start", "measure"))):
            out.add(obj)
    return out


def sensor_names() -> list[str]:
    return sorted(c.__name__ for c in sensor_classes())


def test_every_sensor_class_has_a_case():
    assert len(sensor_names()) >= 3  # points, image with dots, textured with KLT
    assert sorted(CASES) == sensor_names(), "give the new sensor a CASES entry"
    assert all(getattr(sensors_mod, name) is case.cls for name, case in CASES.items())


def build(case: Case, extra: dict | None = None, seed: int | None = None):
    ovr = {**case.overrides, **(extra or {})}
    if seed is not None:
        ovr["seed"] = seed
    cfg = with_overrides(load_config(SCENARIOS / case.scenario), ovr)
    scn = build_scenario(cfg)
    return cfg, scn, make_sensor(cfg, scn)


def episode(case: Case, extra: dict | None = None, seed: int | None = None):
    """Teach F_d and F_i (record stream), start, then N_FRAMES servo frames (servo stream)
    along TWIST from F_i. Returns the sensor, the scenario, the taught and the servo
    measurements."""
    cfg, scn, sensor = build(case, extra, seed)
    rec = rng_for(cfg.seed, STREAM_RECORD)
    m_d = sensor.teach(scn.w_T_d, rec)
    m_i = sensor.teach(scn.w_T_i, rec)
    sensor.start(m_i.uv)
    srv = rng_for(cfg.seed, STREAM_SERVO)
    frames, w_T_c = [], scn.w_T_i
    for _ in range(N_FRAMES):
        frames.append(sensor.measure(w_T_c, srv))
        w_T_c = w_T_c @ se3_exp(TWIST * scn.dt)
    return sensor, scn, [m_d, m_i], frames


def arrays(ms: list[Measurement]) -> list[np.ndarray]:
    out = []
    for m in ms:
        out.append(m.uv)
        if m.image is not None:
            out.append(m.image)
    return out


def _params(f) -> list[tuple[str, object]]:
    return [(p.name, p.default) for p in inspect.signature(f).parameters.values()]


@pytest.mark.parametrize("kind", sensor_names())
def test_every_sensor_follows_the_sensor_protocol(kind):
    case = CASES[kind]
    sensor, scn, taught, frames = episode(case)
    # make_sensor picks this class for this configuration, with the protocol's signatures
    assert type(sensor) is case.cls
    for meth in ("teach", "start", "measure"):
        assert _params(getattr(type(sensor), meth)) == _params(getattr(Sensor, meth)), meth

    # teach at F_d and F_i: pixels in scene-point order, within teach_tol of the projection
    n = len(scn.points_w)
    for m, w_T in zip(taught, (scn.w_T_d, scn.w_T_i), strict=True):
        assert isinstance(m, Measurement)
        uv, Z = view_of(scn, w_T)
        assert m.uv.shape == (n, 2) and m.uv_true.shape == (n, 2) and m.Z.shape == (n,)
        np.testing.assert_array_equal(m.uv_true, uv)
        np.testing.assert_array_equal(m.Z, Z)
        assert np.abs(m.uv - uv).max() <= case.teach_tol, np.abs(m.uv - uv).max()
        # scene-point order: each point is nearest to its own true projection
        dist = np.linalg.norm(m.uv[:, None, :] - uv[None, :, :], axis=2)
        np.testing.assert_array_equal(dist.argmin(axis=1), np.arange(n))
        assert (m.image is None) == (kind == "PointSensor")
    # servo frames after start: tracked in the same order, within track_tol
    for m in frames:
        assert m.uv.shape == (n, 2)
        assert np.abs(m.uv - m.uv_true).max() <= case.track_tol, np.abs(m.uv - m.uv_true).max()

    # same seed: bit-identical (pixels and images), noise off and on
    def run(noise, seed=0):
        _, _, t, f = episode(case, noise, seed)
        return arrays(t), arrays(f), f[-1].uv

    noisy = run(case.noise)
    for first, noise in (((arrays(taught), arrays(frames), frames[-1].uv), {}),
                         (noisy, case.noise)):
        again = run(noise)
        for a, b in zip(first[:2], again[:2], strict=True):
            assert len(a) == len(b)
            assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    # another seed, noise on: the measurements differ (taught pixels or images, servo pixels)
    # (the textured scene also draws its texture from the seed, stream 3)
    other = run(case.noise, seed=1)
    assert not all(np.array_equal(x, y) for x, y in zip(noisy[0], other[0], strict=True))
    assert not np.array_equal(noisy[2], other[2])
    if kind != "TexturedSensor":
        # noise off, the seed draws nothing: another seed gives the same numbers
        quiet = run({}, seed=1)
        for a, b in zip((arrays(taught), arrays(frames)), quiet[:2], strict=True):
            assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_points_sensor_teach_std_replaces_the_servo_noise():
    """``teach(..., std=0)`` gives the exact desired view whatever pixel_noise_std is
    (measurement.desired_noise_std = 0, the paper's Table 2 protocol)."""
    case = CASES["PointSensor"]
    cfg, scn, sensor = build(case, case.noise)
    rng = rng_for(cfg.seed, STREAM_RECORD)
    uv, _ = view_of(scn, scn.w_T_d)
    np.testing.assert_array_equal(sensor.teach(scn.w_T_d, rng, std=0.0).uv, uv)
    assert np.abs(sensor.teach(scn.w_T_d, rng).uv - uv).max() > 0.1  # 1 px noise otherwise


def away_poses(scn):
    """Poses that do not see the target: F_d turned 180 deg about its y axis (points behind
    the camera), and F_d moved 3 m sideways (points in front, outside the image)."""
    behind = scn.w_T_d @ make_T(so3_exp([0.0, np.pi, 0.0]), np.zeros(3))
    aside = scn.w_T_d @ make_T(np.eye(3), [3.0, 0.0, 0.0])
    return {"behind": behind, "aside": aside}


@pytest.mark.parametrize("where", ["behind", "aside"])
@pytest.mark.parametrize("kind", sensor_names())
def test_every_sensor_raises_out_of_view_when_the_target_is_not_in_view(kind, where):
    case = CASES[kind]
    cfg, scn, sensor = build(case)
    w_T = away_poses(scn)[where]
    rng = rng_for(cfg.seed, STREAM_RECORD)
    with pytest.raises(OutOfView):
        sensor.teach(w_T, rng)
    # while servoing, a point that leaves the view is a lost feature
    sensor.start(sensor.teach(scn.w_T_d, rng).uv)
    sensor.measure(scn.w_T_d, rng)
    with pytest.raises(FeatureLost):
        sensor.measure(w_T, rng)
