"""studies.metrics.path_deviation against distances known in closed form."""

import numpy as np
import pytest
from conftest import TOL

from tfvs_cli.studies.metrics import path_deviation

SEGMENT = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
ELL = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]  # an L: along x, then along y


@pytest.mark.parametrize("point", [[0.5, 0.3, 0.0], [0.2, 0.0, -0.3], [0.9, 0.18, 0.24]])
def test_point_off_a_segment(point):
    # the foot of the perpendicular is inside the segment: the distance is |(y, z)| = 0.3
    assert path_deviation([point], SEGMENT) == pytest.approx(0.3, abs=TOL["metric"])


@pytest.mark.parametrize("point, expected", [
    ([1.4, 0.3, 0.0], 0.5),  # beyond the end: distance to (1, 0, 0), a 3-4-5 triangle
    ([-0.3, 0.0, 0.4], 0.5),  # before the start: distance to (0, 0, 0)
    ([2.0, 0.0, 0.0], 1.0),  # on the line, beyond the end
])
def test_point_beyond_the_ends_of_the_nominal(point, expected):
    assert path_deviation([point], SEGMENT) == pytest.approx(expected, abs=TOL["metric"])


def test_polyline_takes_the_nearest_segment_and_the_largest_point():
    path = [
        [0.5, -0.1, 0.0],  # 0.1 from the first segment
        [1.2, 0.5, 0.0],  # 0.2 from the second
        [0.7, 0.6, 0.0],  # 0.6 from the first, 0.3 from the second: 0.3
        [1.3, -0.4, 0.0],  # outside both: 0.5 from the corner (1, 0, 0)
        [1.0, 1.0, 0.0],  # on the nominal
    ]
    per_point = [path_deviation([p], ELL) for p in path]
    np.testing.assert_allclose(per_point, [0.1, 0.2, 0.3, 0.5, 0.0], rtol=0, atol=TOL["metric"])
    assert path_deviation(path, ELL) == pytest.approx(0.5, abs=TOL["metric"])
    assert path_deviation(path[:3], ELL) == pytest.approx(0.3, abs=TOL["metric"])


def test_path_on_the_nominal_and_repeated_nominal_points():
    assert path_deviation(ELL, ELL) == 0.0
    # a zero-length segment (the camera at rest) does not break the distance
    nominal = [ELL[0], ELL[1], ELL[1], ELL[2]]
    assert path_deviation([[1.2, 0.5, 0.0], [0.5, 0.3, 0.0]], nominal) == pytest.approx(
        0.3, abs=TOL["metric"])


def test_single_point_nominal():
    nominal = [[1.0, 2.0, 3.0]]
    assert path_deviation([[1.0, 2.0, 3.0]], nominal) == 0.0
    assert path_deviation([[1.0, 2.0, 3.0], [1.0, 2.3, 3.4]], nominal) == pytest.approx(
        0.5, abs=TOL["metric"])


@pytest.mark.parametrize("path, nominal", [
    (np.zeros((0, 3)), SEGMENT),
    ([[0.5, 0.3, 0.0]], np.zeros((0, 3))),
    (np.zeros((0, 3)), np.zeros((0, 3))),
])
def test_empty_input_is_nan(path, nominal):
    assert np.isnan(path_deviation(path, nominal))


def _bump(n, profile):
    """n samples along x in [0, 1], y = profile(x) (0.3 m at x = 0.5), z = 0."""
    x = np.linspace(0.0, 1.0, n)
    return np.column_stack([x, profile(x), np.zeros(n)])


def _smooth(x):
    return 0.3 * np.sin(np.pi * x)


def _tent(x):
    return 0.3 - 0.6 * np.abs(x - 0.5)


def test_400_samples_are_all_used():
    # up to 400 samples the path is not thinned: a one-sample excursion is found exactly
    path = _bump(400, lambda x: np.zeros_like(x))
    path[1, 2] = 0.25
    assert path_deviation(path, SEGMENT) == pytest.approx(0.25, abs=TOL["metric"])


@pytest.mark.parametrize("n", [1001, 4001, 20001])
def test_long_path_maximum_survives_the_subsampling(n):
    """K > 400 samples are thinned to 400 (indices floor(k (K - 1) / 399)). The deviation of
    each sample is its y, so the true maximum is 0.3 m at x = 0.5, and the kept sample
    nearest the peak is at most h = ceil((K - 1) / 399) / (2 (K - 1)) away in x (<= 1.5e-3).
    The sine bump then misses the peak by at most 0.3 (1 - cos(pi h)) (<= 3.3e-6 m), the tent
    (slope 0.6, a kink at the peak) by at most 0.6 h (<= 9e-4 m, under TOL["subsample"]).
    The thinned maximum never exceeds the true one."""
    h = np.ceil((n - 1) / 399) / (2 * (n - 1))
    eps = TOL["metric"]
    smooth = path_deviation(_bump(n, _smooth), SEGMENT)
    assert 0.3 - 0.3 * (1 - np.cos(np.pi * h)) - eps <= smooth <= 0.3 + eps
    tent = path_deviation(_bump(n, _tent), SEGMENT)
    assert 0.6 * h <= TOL["subsample"]
    assert 0.3 - 0.6 * h - eps <= tent <= 0.3 + eps
    # the dense evaluation (every sample, in chunks that are not thinned) finds 0.3 exactly
    path = _bump(n, _tent)
    dense = max(path_deviation(path[i:i + 400], SEGMENT) for i in range(0, n, 400))
    assert dense == pytest.approx(0.3, abs=eps)
