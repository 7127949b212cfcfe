"""The crossover study's computed statement, table and figure from results.json data."""
import pytest

from kdbirl.report.crossover import Crossover, crossover_figure, crossover_points, crossover_statement, crossover_table


def _results(times: dict[str, list[float]], nevd: dict[str, list[float]], sizes=(4, 8, 16)):
    runs = []
    for i, size in enumerate(sizes):
        for seed in (0, 1):
            methods = {}
            for key in times:
                t = times[key][i]
                methods[key] = {"runtime_s": {"data": 0.1 * t, "fit": 0.0, "sample": 0.8 * t, "total": 0.9 * t,
                                              "metrics": 0.1 * t},
                                "metrics": {"nevd": nevd[key][i] + 0.01 * seed}}
            runs.append({"seed": seed, "sweep": {"key": "env.size", "value": size}, "methods": methods})
    return {"config": {"name": "toy", "sweep": {"key": "env.size", "values": list(sizes)}}, "runs": runs}


def test_points_average_seeds_and_total_includes_metrics():
    pts = crossover_points(_results({"kdbirl": [2.0, 2.0, 2.0], "birl": [1.0, 4.0, 16.0]},
                                    {"kdbirl": [0.0, 0.0, 0.0], "birl": [0.0, 0.0, 0.0]}))
    p = next(p for p in pts if p.method == "birl" and p.n_states == 64)
    assert p.seeds == 2 and p.seconds["total"] == pytest.approx(4.0) and p.seconds["sample"] == pytest.approx(3.2)
    assert p.nevd == pytest.approx(0.005) and p.nevd_std == pytest.approx(0.00707, abs=1e-4)


def test_statement_names_the_first_size_from_which_kdbirl_wins():
    pts = crossover_points(_results({"kdbirl": [2.0, 2.0, 2.0], "birl": [1.0, 4.0, 16.0]},
                                    {"kdbirl": [0.0, 0.02, 0.0], "birl": [0.0, 0.0, 0.0]}))
    text = crossover_statement(pts)
    assert text.startswith("From S = 64 on, KD-BIRL is cheaper")
    assert "Where it is not: at S = 16 it is slower (2.0 s vs 1.0 s)." in text and "S = 256: 0.12" in text
    assert "also" not in text


def test_statement_says_where_kdbirl_is_cheaper_but_less_accurate():
    pts = crossover_points(_results({"kdbirl": [1.0, 1.0, 1.0], "birl": [2.0, 4.0, 8.0]},
                                    {"kdbirl": [0.0, 0.0, 0.3], "birl": [0.0, 0.0, 0.1]}))
    text = crossover_statement(pts)
    assert text.startswith("KD-BIRL is not cheaper than BIRL at equal accuracy at the largest measured size (S = 256)")
    assert "It also is at S = 16, 64." in text and "less accurate (nEVD 0.305 vs 0.105)" in text


def test_table_figure_and_section_applicability():
    res = _results({"kdbirl": [2.0, 2.0, 2.0], "birl": [1.0, 4.0, 16.0], "avril": [3.0, 3.0, 3.0]},
                   {"kdbirl": [0.0, 0.0, 0.0], "birl": [0.0, 0.0, 0.0], "avril": [0.5, 0.5, 0.5]})
    pts = crossover_points(res)
    assert "| 256 | `birl` | 1.60 | 0.00 | 12.80 | 1.60 | 16.00 | 0.005 ± 0.007 | 2 |" in crossover_table(pts)
    fig = crossover_figure(pts)
    assert len(fig.axes) == 3 and fig.axes[0].get_xscale() == "log" and fig.axes[0].get_yscale() == "log"
    with pytest.raises(ValueError, match="env.size"):
        crossover_points({"config": {"sweep": None}, "runs": []})


def test_section_states_the_crossover_for_every_kdbirl_variant(tmp_path):
    from kdbirl.report.registry import ReportContext
    from kdbirl.report.results import Experiment

    res = _results({"kdbirl": [2.0, 2.0, 2.0], "kdbirl@paper": [0.5, 0.5, 0.5], "birl": [1.0, 4.0, 16.0]},
                   {"kdbirl": [0.0, 0.0, 0.0], "kdbirl@paper": [0.0, 0.0, 0.3], "birl": [0.0, 0.0, 0.0]})
    res["config"]["methods"] = {"kdbirl": {}, "kdbirl@paper": {}, "birl": {}}
    exp = Experiment(res, "toy")
    assert Crossover().applies(exp)
    lines = Crossover().render(exp, ReportContext(tmp_path))
    assert lines[2].startswith("`kdbirl`: From S = 64 on, KD-BIRL is cheaper than BIRL")
    assert lines[4].startswith("`kdbirl@paper`: KD-BIRL is not cheaper than BIRL at equal accuracy at the largest")
    assert (tmp_path / "crossover_toy.png").is_file()


def test_a_variant_that_reused_a_training_set_is_charged_for_it():
    """kdbirl@paper beside kdbirl reuses its training set (kdbirl/reuse.py): the table shows its cost alone."""
    res = _results({"kdbirl@paper": [2.0, 2.0, 2.0], "birl": [1.0, 4.0, 16.0]},
                   {"kdbirl@paper": [0.0, 0.0, 0.0], "birl": [0.0, 0.0, 0.0]})
    for run in res["runs"]:
        run["methods"]["kdbirl@paper"]["runtime_s"].update(data_reused=1.5, fit_reused=0.5)
    p = next(p for p in crossover_points(res) if p.method == "kdbirl@paper" and p.n_states == 64)
    assert p.seconds["data"] == pytest.approx(0.2 + 1.5) and p.seconds["fit"] == pytest.approx(0.5)
    assert p.seconds["total"] == pytest.approx(2.0 + 2.0)
