"""Measurement latency: frames between the exposure of a view and the command computed from it.

A real eye-in-hand loop hands the controller, at frame k, the features of an image exposed a
few frames earlier (exposure, transfer, tracking). :class:`DelayedSensor` wraps any
:class:`~tfvs_cli.world.sensors.Sensor`: every frame the wrapped sensor measures the current
pose (so the pixel-noise draws are those of the undelayed loop), and ``measure`` returns the
measurement of frame ``k - d_k`` with

    d_k = latency_frames + j_k,   j_k uniform in {0, ..., latency_jitter_frames},

``j_k`` drawn per frame from the Generator passed to ``measure`` (the run's servo stream),
after the wrapped sensor's own draws. Two rules close the definition:

* **Ordering**: a command never uses a measurement older than one already used, i.e. the
  index used is ``max(k - d_k, index used at frame k - 1)`` (a late frame never overtakes an
  earlier one; with jitter, a frame may be used twice and another skipped).
* **Start**: before any delayed measurement exists (``k - d_k < 0``) the first servo
  measurement (frame 0) is used.

A point lost at frame j (``FeatureLost``, ``OutOfView``) is raised when the frame that needs
measurement j is served, as a real tracker would report it, d frames late; the wrapped sensor
is not called again after a loss.

:attr:`DelayedSensor.current` is the measurement of frame k itself (the view now): metrics
of the camera's path, such as the closest approach of a point to the border, read it, not
the delayed view the controller was handed.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from tfvs_cli.errors import FeatureLost

#: Most frames of delay (latency plus jitter) accepted: one second at 30 Hz.
MAX_LATENCY_FRAMES = 30


class DelayedSensor:
    """A sensor whose servo measurements arrive ``latency_frames`` (+ jitter) frames late.

    Parameters
    ----------
    sensor : Sensor
        The wrapped sensor; ``teach`` and ``start`` pass through undelayed.
    latency_frames : int
        Constant delay d, frames (0 <= d <= :data:`MAX_LATENCY_FRAMES`).
    jitter_frames : int
        Largest extra delay drawn per frame, frames (0: none); d + jitter is bounded by
        :data:`MAX_LATENCY_FRAMES`.
    """

    def __init__(self, sensor, latency_frames: int, jitter_frames: int = 0):
        for name, v in (("latency_frames", latency_frames), ("jitter_frames", jitter_frames)):
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
                raise ValueError(f"{name}: expected an integer >= 0, got {v!r}")
        if latency_frames + jitter_frames > MAX_LATENCY_FRAMES:
            raise ValueError(f"latency_frames + jitter_frames: at most {MAX_LATENCY_FRAMES} "
                             f"frames, got {latency_frames + jitter_frames}")
        self.sensor = sensor
        self.latency_frames, self.jitter_frames = int(latency_frames), int(jitter_frames)
        self._reset()

    def _reset(self) -> None:
        self._k = 0          # frames measured since start
        self._used = 0       # index of the last measurement served
        self._buffer = deque()  # (frame index, Measurement or the exception it raised)
        self._lost = False
        self.current = None  # the newest measurement the wrapped sensor made (frame k)

    def teach(self, w_T_c, rng: np.random.Generator, std: float | None = None):
        """A taught view, undelayed (teach by showing waits for the image)."""
        return self.sensor.teach(w_T_c, rng, std)

    def start(self, teach_uv: np.ndarray) -> None:
        """Start the wrapped sensor and empty the delay line."""
        self.sensor.start(teach_uv)
        self._reset()

    def measure(self, w_T_c, rng: np.random.Generator):
        """The measurement of frame ``k - d_k`` (see the module docstring); ``w_T_c`` is the
        pose now, at frame k."""
        k = self._k
        if not self._lost:
            try:
                item = self.sensor.measure(w_T_c, rng)
            except FeatureLost as exc:  # OutOfView too: a run outcome, served when due
                item, self._lost = exc, True
            else:
                self.current = item
            self._buffer.append((k, item))
        jitter = int(rng.integers(0, self.jitter_frames + 1)) if self.jitter_frames else 0
        self._k += 1
        index = max(k - self.latency_frames - jitter, self._used, 0)
        # after a loss no newer frame exists: the loss is served when its frame is due
        index = min(index, self._buffer[-1][0])
        while self._buffer[0][0] < index:
            self._buffer.popleft()
        self._used = index
        item = self._buffer[0][1]
        if isinstance(item, FeatureLost):
            raise item
        return item
