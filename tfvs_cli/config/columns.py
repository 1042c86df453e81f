"""Column names of study rows: the vocabulary that ``report.metrics`` picks from.

The metrics themselves are computed in :mod:`tfvs_cli.studies.metrics`, which fills exactly
these columns (a test checks it); the names live here because a study file is validated
against them.
"""

#: Columns a run row may carry besides the identifying ones.
METRIC_COLUMNS = (
    "converged", "status", "iterations", "time_s", "settle_time_s",
    "path_length_m", "straight_line_m", "path_ratio", "line_deviation_m",
    "translation_overshoot", "rotation_overshoot_deg", "rotation_path_rad",
    "rotation_needed_rad", "unneeded_rotation_rad", "unneeded_axes", "min_border_distance_px",
    "max_speed_m_s", "max_rate_rad_s",
    "err_T", "err_R", "err_I", "final_feature_error_px",
    "final_translation_error_m", "final_rotation_error_rad",
    "final_dx_m", "final_dy_m", "final_dz_m", "final_rx_deg", "final_ry_deg", "final_rz_deg",
    "path_deviation_m", "wall_s",
)
#: Former names of the final errors, before the report metrics got names of their own
#: (``e_T`` is also the 3-vector error feature (31) in logs): rows of runs.jsonl written
#: earlier are read with these renamed (:func:`tfvs_cli.reports.tables.runs_frame`).
RENAMED_METRICS = {"e_T": "err_T", "e_R": "err_R", "e_I": "err_I"}
#: What ``report.metrics`` may name: the metric columns and the success rate.
REPORT_METRICS = METRIC_COLUMNS + ("success_rate",)
