"""A study run and reported: the runs (resumed), then ``runs.csv``, ``table.csv``,
``table.md``, the figures and the reports index."""

from __future__ import annotations

from tfvs_cli.config.study import Study
from tfvs_cli.reports.index import write_index
from tfvs_cli.reports.tables import write_reports, write_study_meta
from tfvs_cli.studies.runner import StudyResult, run_study
from tfvs_cli.studies.spec import expand_runs


def run_and_report(study: Study, **kwargs) -> StudyResult:
    """:func:`tfvs_cli.studies.runner.run_study` with the same keyword arguments, then the
    study's reports and the index of the folder above it; ``files`` lists what was written.
    """
    study.output.mkdir(parents=True, exist_ok=True)
    write_study_meta(study, study.output, len(expand_runs(study)))
    res = run_study(study, **kwargs)
    res.files = write_reports(study, res.records, study.output)
    write_index(study.output.parent)
    return res
