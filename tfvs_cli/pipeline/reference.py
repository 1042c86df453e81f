"""``tfvs generate-reference``: Algorithm 1 on a dataset, to and from a readable YAML file."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import yaml

from tfvs_cli.config.base import validate
from tfvs_cli.config.io import parse_yaml, read_text
from tfvs_cli.config.reference_file import REFERENCE_FORMAT, ReferenceFile
from tfvs_cli.config.scenario import desired_noise_std
from tfvs_cli.errors import ConfigError, Degenerate
from tfvs_cli.geometry import add_pixel_noise, make_T, pixels_to_normalized, so3_exp
from tfvs_cli.pipeline.outputs import atomic_output
from tfvs_cli.pipeline.record import Dataset
from tfvs_cli.reference import Reference, design_reference_pose, generate_reference
from tfvs_cli.tensor import ErrorElements, RelativePose, relative_pose_from_views
from tfvs_cli.world.scenario import view_of
from tfvs_cli.world.seeding import STREAM_REFERENCE, rng_for


def normalized_views(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """m_i, m_d of a dataset with the intrinsics the controller believes (eq. 2)."""
    K_inv = np.linalg.inv(ds.scenario.K_used)
    return pixels_to_normalized(ds.initial.uv, K_inv), pixels_to_normalized(ds.desired.uv, K_inv)


def compute_reference(ds: Dataset, *, pose: RelativePose | None = None) -> Reference:
    """Algorithm 1 with the dataset's ``reference`` settings.

    With ``reference.real_points`` the simulator captures the view at the designed F*
    (metric scale from the ground truth, the paper's "real points" variant of 6.2.1, and the
    only option when ^dt_i = 0); otherwise m* is transferred by (16).
    """
    cfg = ds.cfg.reference
    m_i, m_d = normalized_views(ds)
    if pose is None:
        pose = relative_pose_from_views(
            m_i, m_d, pure_rotation_threshold=cfg.pure_rotation_threshold_rad,
            refine=cfg.refine_pose)
    d_R_s = None
    if cfg.d_R_s_rotation_deg is not None:
        d_R_s = so3_exp(np.deg2rad(cfg.d_R_s_rotation_deg))
    design = {"d_R_s": d_R_s, "t_scale": cfg.t_scale, "d_t_s": cfg.d_t_s}
    m_s_real = None
    if cfg.real_points:
        R_s, t_s = design_reference_pose(pose, **design)
        w_T_s = ds.scenario.w_T_d @ make_T(R_s, t_s * design_scale(ds, pose))
        uv, Z = view_of(ds.scenario, w_T_s)
        if np.any(Z <= 0):
            raise Degenerate("the designed reference view F* sees points behind it")
        # F* is a taught view like F_d: the same noise protocol
        uv = add_pixel_noise(uv, desired_noise_std(ds.cfg),
                             rng_for(ds.cfg.seed, STREAM_REFERENCE))
        m_s_real = pixels_to_normalized(uv, np.linalg.inv(ds.scenario.K_used))
    return generate_reference(m_i, m_d, pose=pose, m_s_real=m_s_real, **design)


def design_scale(ds: Dataset, pose: RelativePose) -> float:
    """Metres per unit of the designed ^dt_*: |^dt_i| (truth) in general, 1 for pure rotation."""
    if pose.case == "pure_rotation":
        return 1.0
    return float(np.linalg.norm(ds.scenario.d_T_i[:3, 3]))


def true_d_star(ds: Dataset, ref: Reference) -> float:
    """The true d* = |^dt_*| in metres (for the Lyapunov diagnostic (39) only)."""
    return float(np.linalg.norm(ref.d_t_s)) * design_scale(ds, ref.pose)


def _lists(x):
    return np.asarray(x, dtype=float).tolist()


def reference_to_text(ref: Reference, *, dataset: str, provenance: dict) -> str:
    """A reference as readable YAML text (floats round-trip exactly)."""
    p = ref.pose
    doc = {
        "format": REFERENCE_FORMAT,
        "dataset": str(dataset),
        "provenance": dict(provenance),
        "case": p.case,
        "virtual_points": bool(ref.virtual),
        "d_R_i": _lists(p.d_R_i),
        "d_t_i_unit": _lists(p.d_t_i),
        "parallax_rad": float(p.parallax),
        "cheirality": {"chosen": int(p.n_in_front), "runner_up": int(p.n_in_front_runner_up)},
        "T_i": _lists(p.T_i),
        "d_R_s": _lists(ref.d_R_s),
        "d_t_s": _lists(ref.d_t_s),
        "i_R_s": _lists(ref.i_R_s),
        "i_t_s": _lists(ref.i_t_s),
        "T_star": _lists(ref.T_star),
        "m_s": _lists(ref.m_s),
        "T_bar_d": _lists(ref.T_bar_d),
        "Q_bar_d": _lists(ref.Q_bar_d),
        "elements": {"l": ref.elements.l, "l1": ref.elements.l1, "l2": ref.elements.l2,
                     "r": ref.elements.r, "a1": ref.elements.a1, "a2": ref.elements.a2},
    }
    return ("# tfvs reference view (Algorithm 1). Indices are 0-based: "
            "T[j][k][l] = T_(j+1,k+1,l+1)\n"
            + yaml.dump(doc, Dumper=_DUMPER, sort_keys=False, width=100))


#: libyaml's emitter where PyYAML has it: the same text as ``yaml.safe_dump`` (tested), in
#: half the time; every run log's header carries the reference.
_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def save_reference(ref: Reference, path: str | os.PathLike, *, dataset: str,
                   provenance: dict) -> Path:
    """Write a reference as YAML, atomically (check the path first with
    :func:`tfvs_cli.pipeline.outputs.check_output`)."""
    path = Path(path)
    with atomic_output(path) as tmp:
        tmp.write_text(reference_to_text(ref, dataset=dataset, provenance=provenance))
    return path


def load_reference(path: str | os.PathLike, *, config_hash: str | None = None) -> Reference:
    """Read a reference YAML written by :func:`save_reference`.

    Parameters
    ----------
    config_hash : str, optional
        The dataset's configuration hash: a reference generated from another dataset (or an
        older recording of a changed config) is refused.

    Raises
    ------
    ConfigError
        Unreadable file, wrong format version, missing, ill-shaped or non-finite entries
        (named), or a reference of another dataset.
    """
    text = read_text(path, "reference file")
    doc = _parse(text, str(path))
    ref = _reference(doc)
    if config_hash is not None and doc.provenance.get("config_hash") != config_hash:
        raise ConfigError(f"{path}: provenance.config_hash: generated from another dataset "
                          f"({doc.provenance.get('config_hash')}, dataset {config_hash}); run "
                          "generate-reference again")
    return ref


def _parse(text: str, path: str) -> ReferenceFile:
    data = parse_yaml(text, path)
    if not isinstance(data, dict) or data.get("format") != REFERENCE_FORMAT:
        raise ConfigError(f"{path}: format: not a tfvs reference file (format "
                          f"{REFERENCE_FORMAT})")
    return validate(ReferenceFile, data, path)


def reference_from_text(text: str, path: str = "<reference>") -> Reference:
    """Parse a reference written by :func:`reference_to_text`; errors name ``path`` and the key.

    Raises
    ------
    ConfigError
    """
    return _reference(_parse(text, path))


def _reference(doc: ReferenceFile) -> Reference:
    a = np.asarray
    el = doc.elements
    elements = ErrorElements(el.l, el.l1, el.l2, el.r, el.a1, el.a2)
    pose = RelativePose(a(doc.d_R_i, float), a(doc.d_t_i_unit, float), doc.case,
                        doc.parallax_rad, doc.cheirality.chosen, doc.cheirality.runner_up,
                        a(doc.T_i, float))
    return Reference(pose, a(doc.d_R_s, float), a(doc.d_t_s, float), a(doc.i_R_s, float),
                     a(doc.i_t_s, float), a(doc.T_star, float), a(doc.m_s, float),
                     a(doc.T_bar_d, float), a(doc.Q_bar_d, float), elements,
                     doc.virtual_points)
