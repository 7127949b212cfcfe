"""The report's front summary is computed from the results, and names a peer that beats KD-BIRL."""
import math
from types import SimpleNamespace

from kdbirl.report.front import method_summary, recommendation, sbc_verdicts


def _run(seed, scores, seconds, coverage=0.5):
    return {"seed": seed, "true_reward": [0.0], "methods": {
        k: {"metrics": {"nevd": v, "coverage_90": coverage}, "runtime_s": {"total": seconds[k]}} for k, v in scores.items()}}


def _exp(runs, methods, sbc=None):
    return SimpleNamespace(groups=[(None, runs)], methods=methods, results={"runs": runs, "sbc": sbc}, slug="e")


def test_summary_means_and_wins_with_ties_within_tolerance():
    runs = [_run(0, {"kdbirl": 0.2, "birl": 0.1}, {"kdbirl": 1.0, "birl": 3.0}),
            _run(1, {"kdbirl": 0.4, "birl": 0.1 + 1e-9}, {"kdbirl": 3.0, "birl": 5.0})]
    tie = [_run(0, {"kdbirl": 1e-12, "birl": 2e-12}, {"kdbirl": 1.0, "birl": 1.0})]
    s = method_summary([_exp(runs, ["kdbirl", "birl"]), _exp(tie, ["kdbirl", "birl"])])
    assert math.isclose(s["kdbirl"]["nevd"], (0.3 + 1e-12) / 2) and s["kdbirl"]["experiments"] == 2
    assert s["kdbirl"]["won"] == 1 and s["birl"]["won"] == 2  # the second experiment is a tie
    assert math.isclose(s["birl"]["seconds"], (4.0 + 1.0) / 2)


def test_the_recommendation_names_a_more_accurate_peer_and_the_calibration_verdicts():
    runs = [_run(0, {"kdbirl": 0.3, "birl": 0.1}, {"kdbirl": 1.0, "birl": 3.0}, coverage=0.6)]
    sbc = {"config": {"name": "s"}, "methods": {
        "kdbirl": {"headline": "direction", "sims": 100, "quantities": {"direction": {
            "chi_square": {"p": 0.3}, "contraction": 0.95, "contraction_kind": "mean resultant length",
            "coverage": {"0.9": 0.88}}}},
        "birl": {"headline": "direction", "sims": 100, "quantities": {"direction": {
            "chi_square": {"p": 1e-9}, "contraction": 0.99, "contraction_kind": "mean resultant length"}}}}}
    exps = [_exp(runs, ["kdbirl", "birl"], sbc)]
    verdicts = sbc_verdicts(exps)
    assert verdicts["kdbirl"]["passed"] and not verdicts["birl"]["passed"]
    text = "\n".join(recommendation(method_summary(exps), verdicts))
    assert "Most accurate on these problems (mean nEVD over the experiments each ran): `birl` (0.1)" in text
    assert "More accurate here: `birl`." in text and "No peer here is faster." in text
    assert "passes for `kdbirl`; fails for `birl`" in text


def test_the_summary_coverage_is_up_to_scale_where_the_harness_recorded_it():
    runs = [_run(0, {"kdbirl": 0.0, "birl": 0.0}, {"kdbirl": 1.0, "birl": 2.0}, coverage=0.25),
            _run(1, {"kdbirl": 0.0, "birl": 0.0}, {"kdbirl": 1.0, "birl": 2.0}, coverage=0.75)]
    runs[0]["methods"]["kdbirl"]["metrics"]["coverage_90_up_to_scale"] = 1.0  # a linear family's record
    runs[1]["methods"]["kdbirl"]["metrics"]["coverage_90_up_to_scale"] = 0.8
    s = method_summary([_exp(runs, ["kdbirl", "birl"])])
    assert math.isclose(s["kdbirl"]["coverage"], 0.9) and math.isclose(s["birl"]["coverage"], 0.5)
    assert "90 % coverage 0.9" in "\n".join(recommendation(s, {}))


def test_the_summary_ranks_methods_by_their_distance_to_the_exact_posterior():
    runs = [_run(0, {"kdbirl": 0.0, "birl": 0.0, "avril": 0.3}, {"kdbirl": 1.0, "birl": 2.0, "avril": 3.0})]
    for key, w1 in (("kdbirl", 0.2), ("birl", 0.05)):  # avril's record has none: it is left out
        runs[0]["methods"][key]["metrics"]["w1_exact_rewards"] = w1
    other = [_run(0, {"kdbirl": 0.0}, {"kdbirl": 1.0})]  # an experiment only KD-BIRL ran: not in the ranking
    other[0]["methods"]["kdbirl"]["metrics"]["w1_exact_rewards"] = 5.0
    exps = [_exp(runs, ["kdbirl", "birl", "avril"]), _exp(other, ["kdbirl"])]
    exps[0].slug, exps[1].slug = "a", "b"
    s = method_summary(exps)
    assert s["birl"]["w1_exact"] == {"a": 0.05} and s["kdbirl"]["w1_exact"] == {"a": 0.2, "b": 5.0}
    assert s["avril"]["w1_exact"] == {}
    text = "\n".join(recommendation(s, {}))
    assert "Closest to the exact posterior of the expert model" in text and "mean over `a`, where" in text
    assert "`birl` (0.05), `kdbirl` (0.2)." in text
    assert "Closest to the exact posterior" not in "\n".join(recommendation(
        method_summary([_exp([_run(0, {"kdbirl": 0.0}, {"kdbirl": 1.0})], ["kdbirl"])]), {}))


def test_the_summary_coverage_leaves_out_truths_on_the_prior_boundary():
    runs = [_run(0, {"kdbirl": 0.0}, {"kdbirl": 1.0}, coverage=0.0), _run(1, {"kdbirl": 0.0}, {"kdbirl": 1.0}, coverage=0.8)]
    runs[0]["truth_on_prior_boundary"] = True  # Figure 3's vertex truth: no central interval holds it
    assert math.isclose(method_summary([_exp(runs, ["kdbirl"])])["kdbirl"]["coverage"], 0.8)
    runs[1]["truth_on_prior_boundary"] = True
    assert math.isnan(method_summary([_exp(runs, ["kdbirl"])])["kdbirl"]["coverage"])
