"""The report on hand-made results dicts shaped exactly like the harness output.

Three experiments on a 3x3 grid, seeds 0 and 1: ``lin`` (linear, methods
``kdbirl@grid``, ``kdbirl``, ``avril``), ``np`` (nonparametric, ``kdbirl`` and
``avril``) and ``sweep`` (linear, ``env.size`` in {3, 4}). Per-seed numbers
are chosen so that every mean ± sample std is known by hand, e.g. EVD 1 and 3
give ``2 ± 1.41``.
"""
from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import pytest

from kdbirl.report import mean_pm_std, write_report

SEEDS = (0, 1)


def _coords(size: int) -> list[list[int]]:
    return [[x, y] for x in range(size) for y in range(size)]


def _linear_reward(size: int, beta=(-1.0, 1.0)) -> list[float]:
    return [beta[0] * x + beta[1] * y for x, y in _coords(size)]


def _method(name: str, evd: float, total: float, size: int, *, grid: bool = False,
            params: list[float] | None = None) -> dict:
    S = size * size
    rec = {
        "method": name,
        "metrics": {"evd": evd, "evd_posterior": 2 * evd, "nevd": evd / 10, "action_loss": 0.25, "pearson": 0.5,
                    "epic": 0.4, "coverage_90": 0.9},
        "runtime_s": {"data": 0.0, "fit": total / 2, "sample": total / 2, "total": total},
        "posterior_mean_reward": [0.1 * s for s in range(S)],
        "posterior_std_reward": [0.01 * (s + 1) for s in range(S)],
        "diagnostics": {"steps": 10},
    }
    if params is not None:
        rec["posterior_mean_params"] = params
        rec["metrics"]["cosine"] = 0.8
    if grid:
        axis = [-1.0, 0.0, 1.0]
        rec["grid"] = {"axes": [axis, axis], "probs": [[0.0, 0.1, 0.3], [0.0, 0.1, 0.2], [0.0, 0.1, 0.2]]}
    return rec


def _run(seed: int, size: int, family: str, methods: dict[str, dict], sweep: dict | None = None) -> dict:
    S = size * size
    true = _linear_reward(size) if family == "linear" else [1.0 if s == S - 1 else 0.0 for s in range(S)]
    run = {
        "seed": seed,
        "state_coords": _coords(size),
        "true_reward": true,
        "true_params": [-1.0, 1.0] if family == "linear" else list(true),
        "expert_pairs": [[s % S, 0] for s in range(2, 12)],
        "expert_data_s": 0.01,
        "methods": methods,
    }
    if sweep is not None:
        run["sweep"] = sweep
    return run


def _results(name: str, family: str, runs: list[dict], methods: list[str], sweep: dict | None = None) -> dict:
    reward = {"family": family, "true": [-1.0, 1.0] if family == "linear" else None,
              "target": [2, 2] if family == "nonparametric" else None, "prior": None}
    return {
        "format_version": 1,
        "config": {"name": name, "seeds": list(SEEDS), "env": {"size": 3, "slip": 0.0, "gamma": 0.9, "horizon": None},
                   "reward": reward,
                   "demos": {"expert_pairs": 10, "agent": "optimal", "alpha": 1.0, "training_pairs": 200,
                             "training_rewards": 20},
                   "methods": {k: {} for k in methods}, "sweep": sweep, "show_progress": False},
        "versions": {"python": "3.11", "kdbirl": "0.1.0", "torch": "2.13.0"},
        "env": {"state_coords": runs[0]["state_coords"], "size": 3},
        "runs": runs,
    }


def _linear_methods(i: int, size: int = 3) -> dict[str, dict]:
    return {
        "kdbirl@grid": _method("kdbirl-grid", (0.5, 0.7)[i], (0.1, 0.3)[i], size, grid=True, params=[-0.5, 0.5]),
        "kdbirl": _method("kdbirl-svi", (1.0, 3.0)[i], (10.0, 14.0)[i], size, params=[-0.6, 0.4]),
        "avril": _method("avril", (0.2, 0.4)[i], (1.0, 1.0)[i], size),
    }


def linear_results() -> dict:
    return _results("lin", "linear", [_run(s, 3, "linear", _linear_methods(i)) for i, s in enumerate(SEEDS)],
                    ["kdbirl@grid", "kdbirl", "avril"])


def nonparametric_results() -> dict:
    runs = [_run(s, 3, "nonparametric", {"kdbirl": _method("kdbirl-svi", (2.0, 4.0)[i], 5.0, 3),
                                         "avril": _method("avril", (6.0, 8.0)[i], (0.5, 0.7)[i], 3)})
            for i, s in enumerate(SEEDS)]
    return _results("np", "nonparametric", runs, ["kdbirl", "avril"])


def sweep_results() -> dict:
    sweep = {"key": "env.size", "values": [3, 4]}
    runs = [_run(s, size, "linear", _linear_methods(i, size), sweep={"key": "env.size", "value": size})
            for size in (3, 4) for i, s in enumerate(SEEDS)]
    return _results("sweep", "linear", runs, ["kdbirl@grid", "kdbirl", "avril"], sweep=sweep)


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    return write_report([linear_results(), nonparametric_results(), sweep_results()], out)


def _section(text: str, name: str) -> str:
    start = text.index(f"## Experiment `{name}`")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _row(section: str, label: str) -> list[str]:
    line = next(line for line in section.splitlines() if line.startswith(f"| {label} |"))
    return [cell.strip() for cell in line.strip("|").split("|")][1:]


# ---------------------------------------------------------------- numbers

@pytest.mark.parametrize(("values", "text"), [
    ([1.0, 3.0], "2 ± 1.41"),
    ([5.0], "5"),
    ([0.0, 0.0], "0 ± 0"),
    ([1.0, float("nan"), 3.0], "2 ± 1.41 (2/3 finite)"),
    ([], "—"),
    ([20000.0, 30000.0], "2.5e+04 ± 7.07e+03"),
])
def test_mean_pm_std_is_sample_std_to_three_significant_digits(values, text):
    assert mean_pm_std(values) == text


# ---------------------------------------------------------------- files

def test_report_references_exactly_the_pngs_it_wrote(report):
    text = report.read_text()
    referenced = set(re.findall(r"\]\((figures/[^)]+\.png)\)", text))
    written = {p.relative_to(report.parent).as_posix() for p in (report.parent / "figures").glob("*.png")}
    assert referenced == written
    for rel in written:
        assert (report.parent / rel).read_bytes().startswith(b"\x89PNG")


def test_every_experiment_kind_gets_its_figures(report):
    names = {p.name for p in (report.parent / "figures").glob("*.png")}
    assert {"fig1_lin.png", "fig2_lin.png", "fig3_np.png", "fig1_sweep.png", "fig2_sweep.png",
            "scaling_sweep.png"} <= names
    assert "fig1_lin_sweep.png" in names  # the paper's layout: a row per linear experiment
    assert not any(n.startswith(("fig1_np", "fig2_np", "scaling_lin", "scaling_np")) for n in names)


def test_no_temporary_files_are_left(report):
    assert [p.name for p in report.parent.rglob("*") if p.name.endswith(".tmp")] == []


def test_report_opens_with_title_summary_and_versions(report):
    text = report.read_text()
    assert text.startswith("# ")
    assert "| `lin` | linear, β = [-1, 1] | 3 | 10 | 200 | 20 | 0, 1 | `kdbirl@grid`, `kdbirl`, `avril` | — |" \
        in text
    assert "| `sweep` | linear, β = [-1, 1] | 3, 4 (swept) | 10 |" in text and "env.size ∈ {3, 4}" in text
    assert "| `np` | 3.11 | 0.1.0 | 2.13.0 |" in text


# ---------------------------------------------------------------- tables

def test_metric_table_is_mean_and_sample_std_over_seeds(report):
    section = _section(report.read_text(), "lin")
    assert _row(section, "EVD ↓") == ["0.6 ± 0.141", "2 ± 1.41", "0.3 ± 0.141"]
    assert _row(section, "posterior EVD ↓") == ["1.2 ± 0.283", "4 ± 2.83", "0.6 ± 0.283"]
    assert _row(section, "cosine(β̂, β) ↑") == ["0.8 ± 0", "0.8 ± 0", "—"]  # AVRIL has no beta


def test_timing_table_has_every_phase(report):
    section = _section(report.read_text(), "lin")
    assert _row(section, "total (s)") == ["0.2 ± 0.141", "12 ± 2.83", "1 ± 0"]
    assert _row(section, "fit (s)") == ["0.1 ± 0.0707", "6 ± 1.41", "0.5 ± 0"]
    for phase in ("data (s)", "sample (s)"):
        assert len(_row(section, phase)) == 3


def test_a_non_grid_environment_gets_its_metrics_time_and_whole_run(tmp_path):
    """Results of an environment without a grid size (ICU-Sepsis) validate and render,
    with the metrics row and the whole run's time where the harness recorded them."""
    runs = [_run(s, 3, "linear", _linear_methods(i)) for i, s in enumerate(SEEDS)]
    for i, run in enumerate(runs):
        run["state_coords"] = None
        run["run_s"] = (30.0, 50.0)[i]
        for rec in run["methods"].values():
            rec["runtime_s"]["metrics"] = 2.0
    res = _results("icu", "linear", runs, ["kdbirl@grid", "kdbirl", "avril"])
    res["config"]["env"] = {"name": "sepsis", "gamma": 0.9, "inadmissible": "restrict"}
    res["env"] = {"name": "sepsis", "state_coords": None, "size": None}
    res.update(wall_s=61.5, executor="ProcessExecutor")
    section = _section(write_report([res], tmp_path).read_text(), "icu")
    assert _row(section, "metrics (s)") == ["2 ± 0", "2 ± 0", "2 ± 0"]
    assert "A whole run (inputs, every method, every metric) took 40 ± 14.1 s per seed; the `kdbirl run` " \
           "that wrote these results took 61.5 s in all (ProcessExecutor)." in section
    assert "| `icu` | linear, β = [-1, 1] | sepsis | 10 |" in (tmp_path / "report.md").read_text()


def test_report_of_results_without_a_truth_exits_2_with_one_line(tmp_path, capsys):
    import json

    from kdbirl.cli import main

    res = linear_results()
    for run in res["runs"]:
        run["true_reward"] = None  # a behaviour run (kdbirl.behaviour): scripts/env_report.py draws it
    (tmp_path / "results.json").write_text(json.dumps(res))
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "true_reward: got None" in err[0] and "scripts/env_report.py" in err[0]


def test_sweep_gets_a_table_per_value(report):
    section = _section(report.read_text(), "sweep")
    assert "### Metrics (env.size = 3)" in section and "### Metrics (env.size = 4)" in section
    assert "### Timings (env.size = 4)" in section


# ---------------------------------------------------------------- headlines

def test_headline_names_lowest_evd_and_fastest_method_with_numbers(report):
    lin = _section(report.read_text(), "lin")
    assert "lowest mean EVD: `avril` (0.3; next `kdbirl@grid` at 0.6)" in lin
    assert "fastest mean total time: `kdbirl@grid` (0.2 s; slowest `kdbirl` at 12 s)" in lin
    np_section = _section(report.read_text(), "np")
    assert "lowest mean EVD: `kdbirl` (3; next `avril` at 7)" in np_section
    assert "fastest mean total time: `avril` (0.6 s" in np_section


def test_headline_reports_ties(tmp_path):
    res = linear_results()
    for run in res["runs"]:
        run["methods"]["kdbirl"]["metrics"]["evd"] = 0.0
        run["methods"]["avril"]["metrics"]["evd"] = 0.0
    text = write_report([res], tmp_path).read_text()
    assert "lowest mean EVD: a tie between `kdbirl` and `avril` (0; next `kdbirl@grid` at 0.6)" in text


# ---------------------------------------------------------------- validation

def test_empty_results_list_raises(tmp_path):
    with pytest.raises(ValueError, match="results"):
        write_report([], tmp_path)
    assert not (tmp_path / "report.md").exists()


def _drop(path: tuple):
    def edit(res: dict) -> None:
        node = res
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return edit


@pytest.mark.parametrize(("path", "message"), [
    (("runs",), r"results\[0\]\.runs: missing"),
    (("config", "name"), r"results\[0\]\.config\.name: missing"),
    (("config", "demos", "training_rewards"), r"config\.demos\.training_rewards: missing"),
    (("runs", 1, "true_reward"), r"results\[0\]\.runs\[1\]\.true_reward: missing"),
    (("runs", 0, "methods", "avril", "metrics"), r"runs\[0\]\.methods\['avril'\]\.metrics: missing"),
    (("runs", 0, "methods", "kdbirl", "runtime_s", "total"), r"runtime_s\.total: missing"),
    (("runs", 0, "methods", "kdbirl@grid", "grid", "probs"), r"grid\.probs: missing"),
])
def test_missing_key_raises_value_error_naming_it(tmp_path, path, message):
    res = copy.deepcopy(linear_results())
    _drop(path)(res)
    with pytest.raises(ValueError, match=message):
        write_report([res], tmp_path)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_sweeping_config_needs_sweep_in_every_run(tmp_path):
    res = sweep_results()
    del res["runs"][2]["sweep"]
    with pytest.raises(ValueError, match=r"runs\[2\]\.sweep: missing"):
        write_report([res], tmp_path)


def test_reward_of_wrong_length_raises(tmp_path):
    res = linear_results()
    res["runs"][0]["methods"]["avril"]["posterior_mean_reward"] = [0.0] * 4
    with pytest.raises(ValueError, match=r"posterior_mean_reward: got 4 values, expected 9"):
        write_report([res], tmp_path)


def test_duplicate_experiment_names_get_distinct_figures(tmp_path):
    report = write_report([nonparametric_results(), nonparametric_results()], tmp_path)
    names = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert {"fig3_np.png", "fig3_np-2.png"} <= names
    assert "## Experiment `np-2`" in report.read_text()


# ---------------------------------------------------------------- helpers

def test_grid_map_puts_state_x_times_size_plus_y_at_column_x_row_y():
    from kdbirl.envs.gridworld_plots import grid_array

    grid = grid_array(list(range(9)), _coords(3))
    assert grid[2, 0] == 2  # (x, y) = (0, 2): s = 0 * 3 + 2
    assert grid[0, 2] == 6  # (x, y) = (2, 0): s = 2 * 3 + 0


def test_kdbirl_result_shown_prefers_mcmc_then_plain_key():
    from kdbirl.report.reward_maps import kdbirl_key as _kdbirl_key

    svi, nuts, grid = {"method": "kdbirl-svi"}, {"method": "kdbirl-nuts"}, {"method": "kdbirl-grid", "grid": {}}
    assert _kdbirl_key({"kdbirl@grid": grid, "kdbirl": svi, "kdbirl@nuts": nuts}) == "kdbirl"
    assert _kdbirl_key({"kdbirl@grid": grid, "kdbirl@paper": svi, "kdbirl@nuts": nuts}) == "kdbirl@nuts"
    assert _kdbirl_key({"kdbirl@grid": grid, "kdbirl": svi}) == "kdbirl"
    assert _kdbirl_key({"kdbirl@grid": grid, "avril": {"method": "avril"}}) == "kdbirl@grid"
    assert _kdbirl_key({"avril": {"method": "avril"}}) is None


# ---------------------------------------------------------------- sections and the registry

from kdbirl.report import (  # noqa: E402
    Experiment,
    ExperimentSection,
    StudySection,
    experiment_sections,
    median_iqr,
    register_section,
    unregister_section,
)


class _CalibrationSection(StudySection):
    name = "test-calibration"
    key = "calibration"

    def check(self, exp):
        for k, v in self.study(exp)["methods"].items():
            if not 0 <= v["p_value"] <= 1:
                raise ValueError(f"calibration.methods[{k!r}].p_value: got {v['p_value']}, expected [0, 1]")

    def render(self, exp, ctx):
        rows = [f"| `{k}` | {v['p_value']:.3g} |" for k, v in self.study(exp)["methods"].items()]
        return ["### Calibration", "", "| method | p |", "|---|---|", *rows, ""]


@pytest.fixture
def calibration_section():
    register_section(_CalibrationSection)
    yield
    unregister_section("test-calibration")


def test_registered_section_renders_only_results_that_hold_its_key(tmp_path, calibration_section):
    names = [s.name for s in experiment_sections()]
    assert names.index("comparison") < names.index("test-calibration") < names.index("tables")
    with_study = nonparametric_results()
    with_study["calibration"] = {"methods": {"kdbirl": {"p_value": 0.25}}}
    without = copy.deepcopy(nonparametric_results())
    without["config"]["name"] = "plain"
    section = _CalibrationSection()
    assert section.applies(Experiment(with_study, "np")) and not section.applies(Experiment(without, "plain"))
    text = write_report([with_study, without], tmp_path, sections=("header", "test-calibration", "tables")).read_text()
    assert "| `kdbirl` | 0.25 |" in _section(text, "np")
    assert "### Calibration" not in _section(text, "plain")
    assert _section(text, "np").index("### Calibration") < _section(text, "np").index("### Metrics")


def test_a_section_rejecting_its_results_stops_the_report_before_writing(tmp_path, calibration_section):
    res = nonparametric_results()
    res["calibration"] = {"methods": {"kdbirl": {"p_value": 1.5}}}
    with pytest.raises(ValueError, match=r"calibration.methods\['kdbirl'\].p_value: got 1.5"):
        write_report([res], tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_unknown_section_name_raises(tmp_path):
    with pytest.raises(ValueError, match=r"sections: got unknown name\(s\) \['nope'\]"):
        write_report([nonparametric_results()], tmp_path, sections=("header", "nope"))
    assert list(tmp_path.iterdir()) == []


def test_register_section_rejects_what_is_not_a_named_section():
    with pytest.raises(ValueError, match="section"):
        register_section(object)

    class Nameless(ExperimentSection):
        def applies(self, exp):
            return True

    with pytest.raises(ValueError, match="non-empty name"):
        register_section(Nameless)


# ---------------------------------------------------------------- files, fresh and atomic

def _pngs(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "figures").glob("*.png"))}


def test_reused_folder_keeps_no_stale_figures_and_names_follow_content(tmp_path):
    write_report([nonparametric_results()], tmp_path, sections=("header", "fig3"))
    assert set(_pngs(tmp_path)) == {"fig3_np.png"}
    renamed = nonparametric_results()
    renamed["config"]["name"] = "goal"
    report = write_report([renamed], tmp_path, sections=("header", "fig3"))
    assert set(_pngs(tmp_path)) == {"fig3_goal.png"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures", "report.md"]  # no staging folders left
    assert "figures/fig3_np.png" not in report.read_text()


def test_crash_while_drawing_leaves_the_previous_report_intact(tmp_path, monkeypatch):
    from kdbirl.report import comparison

    write_report([nonparametric_results()], tmp_path, sections=("header", "fig3"))
    before_text, before_pngs = (tmp_path / "report.md").read_text(), _pngs(tmp_path)

    def crash(exp):
        raise RuntimeError("disk full")

    monkeypatch.setattr(comparison, "comparison_bars", crash)
    renamed = nonparametric_results()
    renamed["config"]["name"] = "goal"
    with pytest.raises(RuntimeError, match="disk full"):
        write_report([renamed], tmp_path, sections=("header", "comparison"))
    assert (tmp_path / "report.md").read_text() == before_text
    assert _pngs(tmp_path) == before_pngs
    assert sorted(p.name for p in tmp_path.iterdir()) == ["figures", "report.md"]


# ---------------------------------------------------------------- the method comparison

def test_every_experiment_gets_the_method_comparison_figures(report):
    names = {p.name for p in (report.parent / "figures").glob("*.png")}
    for exp in ("lin", "np", "sweep"):
        assert {f"compare_{exp}.png", f"bars_{exp}.png"} <= names
    lin = _section(report.read_text(), "lin")
    assert "![Method comparison: posterior mean and std" in lin and "(figures/compare_lin.png)" in lin


def test_comparison_maps_put_all_methods_on_one_colour_scale_per_row():
    from kdbirl.report.comparison import comparison_maps

    res = linear_results()
    run = res["runs"][0]
    run["methods"]["avril"]["posterior_mean_reward"] = [-2.0 + 0.5 * s for s in range(9)]
    run["methods"]["avril"]["posterior_std_reward"] = [0.3] * 9
    fig = comparison_maps(Experiment(res, "lin"))
    axes = [ax for ax in fig.axes if ax.images]
    by_title = {ax.get_title(): ax.images[0].norm for ax in axes}
    methods = ("kdbirl@grid", "kdbirl", "avril")
    mean_norms = [by_title[f"{k}\nposterior mean"] for k in methods]
    std_norms = [by_title[f"{k}\nposterior std"] for k in methods]
    assert {(n.vmin, n.vmax) for n in mean_norms} == {(-2.0, 2.0)}  # avril's -2 .. 2 spans the others' 0 .. 0.8
    assert {(n.vmin, n.vmax) for n in std_norms} == {(0.0, 0.3)}


def test_maps_fall_back_to_the_state_index_without_grid_coordinates():
    from kdbirl.envs.gridworld_plots import GridPlotter
    from kdbirl.envs.plotting import IndexPlotter, register_state_plotter, state_plotter, unregister_state_plotter
    from kdbirl.report.comparison import comparison_maps
    from kdbirl.report.figures import plt

    res = nonparametric_results()
    assert isinstance(state_plotter(res["runs"][0]), GridPlotter)
    for run in res["runs"]:
        del run["state_coords"]
    assert isinstance(state_plotter(res["runs"][0]), IndexPlotter)
    fig = comparison_maps(Experiment(res, "np"))
    strips = [ax.images[0].get_array().shape for ax in fig.axes if ax.images]
    assert strips and set(strips) == {(1, 9)}  # one row of 9 states per map
    plt.close(fig)
    seen = []

    def declines(run):
        seen.append(run["seed"])

    register_state_plotter(declines)  # asked first
    try:
        assert isinstance(state_plotter(res["runs"][0]), IndexPlotter) and seen == [0]
    finally:
        unregister_state_plotter(declines)


# ---------------------------------------------------------------- spreads never cross impossible values

def test_median_iqr_whiskers_stay_inside_the_data():
    s = median_iqr([0.0, 0.0, 0.0, 10.0, None, float("nan")])
    assert (s.median, s.q1, s.q3, s.points) == (0.0, 0.0, 2.5, (0.0, 0.0, 0.0, 10.0))
    assert math.isnan(median_iqr([None]).median)


def _lower_whiskers(ax) -> list[float]:
    from matplotlib.container import ErrorbarContainer

    lows = []
    for c in ax.containers:
        if isinstance(c, ErrorbarContainer):
            for segments in (lc.get_segments() for lc in c.lines[2]):
                lows += [float(min(seg[:, 1])) for seg in segments]
    return lows


def test_drawn_lower_whiskers_never_go_below_the_smallest_seed():
    from kdbirl.report.comparison import comparison_bars
    from kdbirl.report.figures import plt
    from kdbirl.report.scaling import scaling_figure

    res = sweep_results()
    for run in res["runs"]:  # EVD 0 for seed 0 and 9 for seed 1: mean - std would be -1.9
        for rec in run["methods"].values():
            rec["metrics"]["evd"] = 0.0 if run["seed"] == 0 else 9.0
    exp = Experiment(res, "sweep")
    for fig in (scaling_figure(exp), comparison_bars(exp)):
        evd_ax = next(ax for ax in fig.axes if "EVD" in (ax.get_ylabel() + ax.get_title())
                      and "nEVD" not in (ax.get_ylabel() + ax.get_title()))
        lows = _lower_whiskers(evd_ax)
        assert lows and min(lows) >= 0.0
        assert min(lows) == pytest.approx(2.25)  # the first quartile of {0, 9}
        plt.close(fig)


def test_exact_reference_line_and_the_new_metric_labels():
    from kdbirl.report.tables import exact_reference_text, metric_keys, metric_label

    grid = [{"reference": {"method": "exact", "sampler": "grid", "nevd": v}} for v in (0.1, 0.3)]
    text = exact_reference_text(grid)
    assert "on a grid over the prior box" in text and "nEVD 0.2 ± 0.141" in text and "R-hat" not in text
    rwm = [{"reference": {"method": "exact", "sampler": "rwm", "nevd": 0.0, "r_hat_max": h}} for h in (1.02, 1.07)]
    assert "started at the truth" in exact_reference_text(rwm) and "largest R-hat 1.07" in exact_reference_text(rwm)
    assert exact_reference_text([{"seed": 0}]) == ""
    assert metric_label("w1_exact_rewards") == "W1 to exact, rewards ↓"
    assert metric_label("coverage_90_up_to_scale") == "90% coverage up to scale (target 0.9)"
    keys = metric_keys([{"methods": {"m": {"metrics": dict.fromkeys(
        ["w1_exact_params", "coverage_90_up_to_scale", "nevd", "coverage_90", "nevd_minus_exact"], 0.0)}}}])
    assert keys == ["nevd", "nevd_minus_exact", "coverage_90", "coverage_90_up_to_scale", "w1_exact_params"]
