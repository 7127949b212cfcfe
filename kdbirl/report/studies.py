"""Where studies beyond the paper's experiments plug into the report (calibration, scale, real tasks).

A study that adds results under its own key (top level of ``results.json``, or in each
run) subclasses :class:`StudySection`, names the key, and renders it; the section then
appears for exactly the experiments whose results hold that key, after the paper's
figures and the method comparison and before the tables. Registered in the library with
:func:`~kdbirl.report.register_section`, or from another package through the entry
point group ``kdbirl.report_sections``::

    # setup.cfg of the other package
    [options.entry_points]
    kdbirl.report_sections =
        calibration = mypackage.report:CalibrationSection

    # mypackage/report.py
    from kdbirl.report import StudySection, md_table

    class CalibrationSection(StudySection):
        name = "calibration"
        key = "calibration"  # results["calibration"] = {"methods": {key: {"p_value": ...}}}

        def render(self, exp, ctx):
            rows = [[f"`{k}`", f"{v['p_value']:.3g}"] for k, v in self.study(exp)["methods"].items()]
            return ["### Calibration", "", md_table(["method", "chi-square p"], rows), ""]
"""
from __future__ import annotations

from typing import Any, ClassVar

from kdbirl.report.registry import ExperimentSection
from kdbirl.report.results import Experiment


class StudySection(ExperimentSection):
    """An experiment section for the results of one study, found under ``key``.

    Applies when the results hold ``key`` at the top level or in any run; :meth:`study`
    and :meth:`run_studies` hand over what is there. Subclasses set ``name``, ``key``
    and implement :meth:`render` (and :meth:`check`, to reject malformed study results).
    """

    key: ClassVar[str] = ""
    order = 70

    def applies(self, exp: Experiment) -> bool:
        return bool(self.key) and (self.key in exp.results or any(self.key in r for r in exp.results["runs"]))

    def study(self, exp: Experiment) -> Any:
        """The study's top-level results (``None`` if it only has per-run ones)."""
        return exp.results.get(self.key)

    def run_studies(self, exp: Experiment) -> list[tuple[dict[str, Any], Any]]:
        """``(run, the run's study results)`` for every run that has them, in sweep-value and seed order."""
        return [(run, run[self.key]) for _, runs in exp.groups for run in runs if self.key in run]
