"""The measurement protocol of a study in words, read off its resolved run configurations:
what every table header states (set-up, noisy views, teaching, horizon, success)."""

from __future__ import annotations

from tfvs_cli import jit
from tfvs_cli.config.scenario import noise_protocol
from tfvs_cli.config.study import Study
from tfvs_cli.studies.spec import expand_runs


def _distinct(values) -> list:
    return list(dict.fromkeys(values))


def _visibility(cfg) -> str:
    pv = cfg.measurement.partial_visibility
    if pv is None or not pv.enabled:
        return "a point that leaves the image ends the run"
    return (f"partial visibility: a point's weight is 0 within {pv.margin_px:g} px of the "
            f"border and 1 beyond {pv.margin_px + pv.ramp_px:g} px (smoothstep between)")


def _latency(cfg) -> str:
    m = cfg.measurement
    if not m.latency_frames and not m.latency_jitter_frames:
        return "none (each command uses the frame exposed with it)"
    jitter = f" + a jitter of 0 to {m.latency_jitter_frames}" if m.latency_jitter_frames else ""
    return f"{m.latency_frames} frame{'s' if m.latency_frames != 1 else ''}{jitter}"


def protocol_lines(study: Study) -> list[str]:
    """The measurement protocol of a study, read off its resolved run configurations: plant
    and camera, which views are noisy, visibility and latency, the horizon and early stop, the
    success thresholds, and what computed the kernels' maths."""
    runs = expand_runs(study)
    cfgs = [r.cfg for r in runs]
    setups = _distinct(f"{c.plant.type} plant, {c.camera.mode} camera "
                       f"{c.camera.width}×{c.camera.height}" for c in cfgs)
    noise = _distinct(noise_protocol(c, teach=False) for c in cfgs)
    frames: dict[int, list] = {}
    for r in runs:
        frames.setdefault(r.cfg.measurement.teach_frames, []).append(r.method)
    teaching = [f"{n} frame{'s' if n > 1 else ''} averaged per taught view"
                + (f" ({', '.join(dict.fromkeys(labels))})" if len(frames) > 1 else "")
                for n, labels in frames.items()]
    horizon = _distinct(
        f"at most {c.stop.max_iterations} frames "
        f"({c.stop.max_iterations / c.camera.rate_hz:.0f} s at "
        f"{c.camera.rate_hz:g} Hz), "
        + (f"early stop when the method's own error falls below {c.stop.error_tol:g}"
           if c.stop.error_tol > 0 else "no early stop")
        + (f", or when it stalls for {c.stop.stall_frames} frames"
           if c.stop.stall_frames else "") for c in cfgs)
    success = _distinct(f"final err_T < {c.stop.success_translation_m:g} m and err_R < "
                        f"{c.stop.success_rotation_deg:g}°" for c in cfgs)
    lines = ["## Protocol", ""]
    lines.append("- Set-up: " + "; ".join(setups) + ".")
    if len(noise) <= 8:
        lines.append("- Noise: " + "; ".join(noise) + ".")
    else:
        lines.append(f"- Noise: {len(noise)} protocols across the levels (see `runs.jsonl`).")
    lines.append("- Teaching: " + "; ".join(teaching) + ".")
    lines.append("- Visibility: " + "; ".join(_distinct(_visibility(c) for c in cfgs)) + ".")
    latency = _distinct(_latency(c) for c in cfgs)
    lines.append(("- Latency: " if len(latency) == 1 else "- Latency (frames): ")
                 + "; ".join(latency) + ".")
    lines.append("- Horizon: " + "; ".join(horizon) + ".")
    lines.append("- Success (`converged`): " + " or ".join(success) + ", or the method's "
                 "error below the early-stop tolerance; a run that loses a point is "
                 "`feature_loss`. A start with the target out of view is `out_of_view` and "
                 "is left out of `success_rate`.")
    lines.append(f"- Kernels: {_kernels()} in the process that wrote this table; runs "
                 "resumed from `runs.jsonl` keep the numbers of the process that ran them "
                 "(compiled and numpy paths agree to 1e-10).")
    return lines + [""]


def _kernels() -> str:
    path = jit.describe()
    return "numpy (the reference twins)" if path == "numpy" else f"compiled, {path}"
