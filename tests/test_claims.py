"""The statements of docs/results.md of the form "for every model" or "none of", computed
from the committed records: a record that breaks one fails here, as does a page that says
another number. Each `claim_*` function takes the results folder, so it can be run on a copy."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from lab import runs

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(os.environ.get("MSE2C_RESULTS", ROOT / "results"))
PAGE = " ".join((ROOT / "docs" / "results.md").read_text().split())   # one line
FIRST_FIVE = runs.table1_rows(runs.DEFAULT_PARTS)


def _records(rows, results, seeds=3, name="metrics.json"):
    """(row, seed, the record's JSON) of each model of the rows with a record."""
    found = []
    for row in rows:
        for s in runs._row_seeds(row, range(seeds)):
            path = results / "table1" / f"{runs._slug(row.name)}-seed{s}" / name
            if path.exists():
                found.append((row, s, json.loads(path.read_text())))
    return found


def _mean(m, key):
    return m[key]["mean"]


def claim_next_state_above_state(results=RESULTS):
    """Every model of Table 1's first five parts has its next state loss 0.3 to 1.3 nats above
    its state loss. -> (count, smallest gap, largest gap)."""
    gaps = [_mean(m, "next_state_loss") - _mean(m, "state_loss")
            for _, _, m in _records(FIRST_FIVE, results)]
    assert all(0.3 <= g <= 1.3 for g in gaps), gaps
    return len(gaps), min(gaps), max(gaps)


def claim_public_protocol(results=RESULTS):
    """Every linear model of the first five parts: the public protocol's next state loss below
    its state loss, that state loss in 12.4 to 26.6, its next within 0.15 of ours."""
    linear = [m for row, _, m in _records(FIRST_FIVE, results)
              if row.options.get("transition") != "nonlinear"]
    state = [_mean(m, "state_loss_public") for m in linear]
    assert all(_mean(m, "next_state_loss_public") < _mean(m, "state_loss_public") for m in linear)
    assert 12.4 <= min(state) and max(state) <= 26.6, (min(state), max(state))
    assert max(abs(_mean(m, "next_state_loss_public") - _mean(m, "next_state_loss"))
               for m in linear) <= 0.15
    return len(linear)


def _wrong(records):
    return sorted((row.name, s) for row, s, m in records if not runs._right(m))


def claim_wrong_maps(results=RESULTS):
    """Which maps are wrong: 4 of the 18 of the mean and consistency parts (named), none of
    the 26 of the first five parts that decode the samples, all six of the public recipe's,
    and ms-E2C(3) drawing from Q^j."""
    parts = runs.TABLE1_PARTS
    means = _records(parts["mean"] + parts["consistency"], results)
    samples = _records(parts["table1"] + parts["ablation"] + parts["deconv"], results)
    recipe = _records(parts["recipe"] + tuple(r for r in parts["length"] if "recipe" in r.name),
                      results)
    assert (len(means), len(samples), len(recipe)) == (18, 26, 6)
    assert _wrong(means) == [("E2C, mean", 2), ("ms-E2C(3), mean", 1), ("ms-E2C(3), mean", 2),
                             ("ms-E2C(7), mean, consistency 40", 2)]
    assert _wrong(samples) == [] and len(_wrong(recipe)) == 6
    assert _wrong(_records(parts["marginal"], results)) == [("ms-E2C(3), marginal", 0)]


def claim_plain_ilqr(results=RESULTS):
    """Plain iLQR on the corner tasks: every method's average 0.23 to 0.31, every model at
    most 0.31, the exact model 0.29. -> (lowest model, its models)."""
    scores = {}
    for row, s, a in _records(runs.TABLE1, results, name="analysis.json"):
        scores.setdefault(row.name, []).append(a["corner"]["ilqr"]["score"])
    assert len(scores) == 6 and all(len(v) == 3 for v in scores.values())
    assert all(0.225 <= np.mean(v) < 0.315 for v in scores.values()), scores
    every = [x for v in scores.values() for x in v]
    exact = json.loads((results / "table1" / "exact-model.json").read_text())["analysis"]
    assert max(every) < 0.315 and round(exact["corner"]["ilqr"]["score"], 2) == 0.29
    return min(every)


def claim_longer_is_lower(results=RESULTS):
    """docs/training.md: every configuration of the length part ends with lower state and
    next state losses (ours) than at Table 1's length, on each seed both have. -> how many
    configurations."""
    short = {row.name: row for row in runs.table1_rows(tuple(runs.TABLE1_PARTS))}
    pairs = 0
    for row in runs.TABLE1_PARTS["length"]:
        base = short[row.name.removesuffix(", long")]
        for _, s, long_ in _records([row], results):
            path = results / "table1" / f"{runs._slug(base.name)}-seed{s}" / "metrics.json"
            if path.exists():
                m = json.loads(path.read_text())
                assert all(_mean(long_, k) < _mean(m, k) for k in
                           ("state_loss", "next_state_loss")), (row.name, s)
                pairs += s == 0
    return pairs


LONG_MEANS = [row for row in runs.TABLE1_PARTS["length"] if ", mean, long" in row.name]


def claim_long_means_order(results=RESULTS):
    """README and docs/results.md: at five times the length with the means decoded, on each of
    the three seeds, E2C's next state loss is below ms-E2C(5)'s and ms-E2C(5)'s below
    ms-E2C(7)'s. -> (the three means over seeds, [least, largest] of each gap over seeds)."""
    by = {}
    for row, s, m in _records(LONG_MEANS, results):
        by.setdefault(s, {})[row.name.split(",")[0]] = _mean(m, "next_state_loss")
    assert sorted(by) == [0, 1, 2], by
    gaps = {"ms-E2C(5) - E2C": [], "ms-E2C(7) - ms-E2C(5)": []}
    for losses in by.values():
        gaps["ms-E2C(5) - E2C"].append(losses["ms-E2C(5)"] - losses["E2C"])
        gaps["ms-E2C(7) - ms-E2C(5)"].append(losses["ms-E2C(7)"] - losses["ms-E2C(5)"])
    assert all(g > 0 for gs in gaps.values() for g in gs), gaps
    means = [np.mean([by[s][name] for s in by]) for name in ("E2C", "ms-E2C(5)", "ms-E2C(7)")]
    return means, {k: [min(v), max(v)] for k, v in gaps.items()}


@pytest.mark.parametrize("claim", [claim_next_state_above_state, claim_public_protocol,
                                   claim_wrong_maps, claim_plain_ilqr, claim_longer_is_lower,
                                   claim_long_means_order])
def test_every_computed_statement_of_the_results_holds_on_the_records(claim):
    claim()


def test_the_page_says_the_numbers_the_records_give():
    count, low, high = claim_next_state_above_state()
    assert f"every one of the {count} models of Table 1's" in PAGE
    assert f"{low:.1f} to {high:.1f} nats above the state loss" in PAGE
    assert f"of the {claim_public_protocol()} models with a linear transition" in PAGE
    assert "where none of the 26 of Table 1's first five parts that decode the" in PAGE
    assert f"as little as {claim_plain_ilqr():.3f}" in PAGE
    means, gaps = claim_long_means_order()
    readme = " ".join((ROOT / "README.md").read_text().split())
    for page in (PAGE, readme):
        assert "next state {:.2f}, {:.2f}, {:.2f} for E2C, ms-E2C(5), (7)".format(*means) in page
        assert "E2C ahead of ms-E2C(5) by {:.2f} to {:.2f} nats".format(
            *gaps["ms-E2C(5) - E2C"]) in page
        assert "ms-E2C(7) last, {:.2f} to {:.2f} behind ms-E2C(5)".format(
            *gaps["ms-E2C(7) - ms-E2C(5)"]) in page
    training = " ".join((ROOT / "docs" / "training.md").read_text().split())
    words = ("no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine")
    assert (f"Of the {words[claim_longer_is_lower()]} configurations trained at five times "
            "the length") in training
