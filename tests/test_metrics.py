"""Metrics: parity with Python-loop references, the exact beta search, edge cases and tables."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vhr_jax import metrics
from vhr_jax.models import baselines, losses


def random_frames(seed, frames=7, points=40, contact_fraction=0.3, levels=None, dtype=np.float64):
    """Random (force_pred, contact_prob, target_force, mask, valid) with padding and invalid frames.

    ``levels`` quantises the probabilities to that many values so that many points tie.
    """
    rng = np.random.default_rng(seed)
    mask = rng.random((frames, points)) < 0.8
    valid = rng.random(frames) < 0.75
    valid[0] = True
    target = np.where(rng.random((frames, points)) < contact_fraction, rng.exponential(0.5, (frames, points)), 0.0)
    target[~mask] = rng.exponential(0.5, target[~mask].shape)  # padded labels must not count
    pred = target + rng.normal(0.0, 0.2, target.shape)
    prob = rng.random((frames, points))
    prob = np.clip(0.6 * prob + 0.4 * (target > 0), 0.0, 1.0)
    if levels is not None:
        prob = np.round(prob * (levels - 1)) / (levels - 1)
    return pred.astype(dtype), prob.astype(dtype), target.astype(dtype), mask, valid


def loop_points(target, mask, valid, contact_only):
    """(frame, point) indices selected by a plain loop."""
    out = []
    for f in range(mask.shape[0]):
        for n in range(mask.shape[1]):
            if valid[f] and mask[f, n] and (not contact_only or target[f, n] > 0):
                out.append((f, n))
    return out


def loop_mean(values):
    return sum(values) / len(values) if values else math.nan


def loop_scores(prob, target, mask, valid, beta):
    tp = fp = fn = 0
    for f, n in loop_points(target, mask, valid, contact_only=False):
        predicted, actual = float(prob[f, n]) > beta, float(target[f, n]) > 0
        tp += predicted and actual
        fp += predicted and not actual
        fn += actual and not predicted
    return tp, fp, fn


def loop_f1(tp, fp, fn):
    return 1.0 if tp + fp + fn == 0 else 2 * tp / (2 * tp + fp + fn)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_force_mae_mean_force_and_relative_error_equal_loop(seed):
    pred, _, target, mask, valid = random_frames(seed)
    contact = loop_points(target, mask, valid, contact_only=True)
    assert contact  # the fixture has contact points
    mae = loop_mean([abs(float(pred[i]) - float(target[i])) for i in contact])
    mean = loop_mean([float(target[i]) for i in contact])
    assert metrics.force_mae(pred, target, mask, valid) == pytest.approx(mae, rel=1e-12)
    assert metrics.mean_contact_force(target, mask, valid) == pytest.approx(mean, rel=1e-12)
    assert metrics.relative_error(mae, mean) == pytest.approx(mae / mean, rel=1e-12)
    # Jax inputs, and valid=None counting every frame.
    everything = loop_points(target, mask, np.ones_like(valid), contact_only=True)
    want = loop_mean([abs(float(pred[i]) - float(target[i])) for i in everything])
    assert metrics.force_mae(jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32),
                             jnp.asarray(mask)) == pytest.approx(want, rel=1e-6)


def test_force_metrics_without_contact_points_are_nan():
    pred, _, target, mask, valid = random_frames(3)
    none = np.where(mask, 0.0, target)  # positive labels only at padded points
    assert math.isnan(metrics.force_mae(pred, none, mask, valid))
    assert math.isnan(metrics.mean_contact_force(none, mask, valid))
    assert math.isnan(metrics.relative_error(0.1, math.nan))
    assert math.isnan(metrics.relative_error(0.1, 0.0))
    no_frames = np.zeros_like(valid)
    assert math.isnan(metrics.force_mae(pred, target, mask, no_frames))
    # Contact only in an invalid frame: not counted.
    only_invalid = np.zeros_like(target)
    only_invalid[1] = 1.0
    frames = np.array([True, False] + [True] * (len(valid) - 2))
    assert math.isnan(metrics.force_mae(pred, only_invalid, np.ones_like(mask), frames))


@pytest.mark.parametrize("seed,beta", [(0, 0.5), (1, 0.3), (2, 0.8), (3, 0.0), (4, 1.0)])
def test_contact_scores_equal_loop(seed, beta):
    _, prob, target, mask, valid = random_frames(seed, levels=11)
    tp, fp, fn = loop_scores(prob, target, mask, valid, beta)
    got = metrics.contact_scores(prob, target, mask, valid, beta)
    assert (got["tp"], got["fp"], got["fn"]) == (tp, fp, fn)
    assert got["f1"] == pytest.approx(loop_f1(tp, fp, fn), rel=1e-12)
    assert got["precision"] == pytest.approx(tp / (tp + fp) if tp + fp else 1.0, rel=1e-12)
    assert got["recall"] == pytest.approx(tp / (tp + fn) if tp + fn else 1.0, rel=1e-12)
    assert metrics.contact_f1(prob, target, mask, valid, beta) == got["f1"]
    selected = mask & valid[:, None]
    assert got["f1"] == pytest.approx(baselines.f1_score((prob > beta)[selected], (target > 0)[selected]))


def test_contact_scores_edge_cases():
    _, prob, target, mask, valid = random_frames(5)
    zero = np.zeros_like(target)
    nothing = metrics.contact_scores(prob, zero, mask, valid, beta=1.0)  # no contact, none predicted
    assert (nothing["f1"], nothing["precision"], nothing["recall"]) == (1.0, 1.0, 1.0)
    assert (nothing["tp"], nothing["fp"], nothing["fn"]) == (0, 0, 0)
    missed = metrics.contact_scores(prob, target, mask, valid, beta=1.0)  # contact, none predicted
    assert (missed["f1"], missed["precision"], missed["recall"]) == (0.0, 1.0, 0.0)
    empty = metrics.contact_scores(prob, target, np.zeros_like(mask), valid)
    assert all(math.isnan(empty[k]) for k in ("f1", "precision", "recall"))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metrics.contact_scores(np.where(mask, np.nan, prob), target, mask, valid)
    with pytest.raises(ValueError, match="shape"):
        metrics.contact_scores(prob[:, :-1], target, mask, valid)
    with pytest.raises(ValueError, match="valid"):
        metrics.contact_scores(prob, target, mask, valid[:-1])


def distinct_cut_f1s(prob, target, mask, valid):
    """Loop F1 of every cut 'prob >= u' over the distinct probabilities u, and of 'nothing'."""
    points = loop_points(target, mask, valid, contact_only=False)
    p = [float(prob[i]) for i in points]
    y = [float(target[i]) > 0 for i in points]
    scores = []
    for cut in sorted(set(p)) + [math.inf]:
        tp = sum(pi >= cut and yi for pi, yi in zip(p, y))
        fp = sum(pi >= cut and not yi for pi, yi in zip(p, y))
        fn = sum(pi < cut and yi for pi, yi in zip(p, y))
        scores.append(loop_f1(tp, fp, fn))
    return scores


@pytest.mark.parametrize("seed,levels,dtype", [(0, None, np.float64), (1, 7, np.float64), (2, None, np.float32),
                                               (3, 21, np.float32)])
def test_choose_beta_is_the_best_cut(seed, levels, dtype):
    _, prob, target, mask, valid = random_frames(seed, levels=levels, dtype=dtype)
    beta = metrics.choose_beta(prob, target, mask, valid)
    best = metrics.contact_f1(prob, target, mask, valid, beta)
    assert best == pytest.approx(max(distinct_cut_f1s(prob, target, mask, valid)), rel=1e-12)
    selected = mask & valid[:, None]
    p, y = prob[selected].astype(np.float64), target[selected] > 0
    fine = np.linspace(-0.01, 1.01, 2041)
    assert all(best >= baselines.f1_score(p > t, y) for t in fine)
    # Representable in the input's precision: a float32 comparison makes the same cut.
    assert float(dtype(beta)) == beta
    np.testing.assert_array_equal(prob[selected] > dtype(beta), p > beta)
    # The smallest beta among equals: any smaller threshold predicting more is worse.
    more = p[p <= beta]
    if more.size:
        assert metrics.contact_f1(prob, target, mask, valid, float(np.nextafter(more.max(), -1))) < best
    prob32 = prob.astype(np.float32)
    assert metrics.choose_beta(jnp.asarray(prob32), jnp.asarray(target), jnp.asarray(mask),
                               jnp.asarray(valid)) == metrics.choose_beta(prob32, target, mask, valid)


def test_choose_beta_rules_at_the_extremes():
    mask, valid = np.ones((1, 4), bool), np.ones(1, bool)
    # Ties: predicting {0.9} or all four both score F1 = 2/3: the smaller beta wins.
    prob = np.array([[0.9, 0.7, 0.6, 0.2]])
    target = np.array([[1.0, 0.0, 0.0, 1.0]])
    f1s = {b: metrics.contact_f1(prob, target, mask, valid, b) for b in (0.95, 0.8, 0.65, 0.4, 0.1)}
    assert f1s[0.8] == f1s[0.1] == max(f1s.values()) == pytest.approx(2 / 3)
    assert metrics.choose_beta(prob, target, mask, valid) == pytest.approx(0.1)
    # Everything in contact, the smallest probability 0: a beta just below 0.
    beta = metrics.choose_beta(np.array([[0.0, 0.3, 0.5, 1.0]]), np.ones((1, 4)), mask, valid)
    assert beta < 0 and beta == np.nextafter(0.0, -1.0)
    # Everything in contact, smallest probability 0.2: half of it.
    assert metrics.choose_beta(np.array([[0.2, 0.3, 0.5, 1.0]]), np.ones((1, 4)), mask, valid) == 0.1
    # No contact at all: predict nothing, beta = the largest probability.
    assert metrics.choose_beta(np.array([[0.2, 0.3, 0.5, 1.0]]), np.zeros((1, 4)), mask, valid) == 1.0
    # Adjacent floats: no midpoint exists (float32 rounds it onto the lower one for 0.5 and
    # onto the upper one for the next float); the lower one reproduces the cut.
    for a in (np.float32(0.5), np.nextafter(np.float32(0.5), np.float32(1.0))):
        b = np.nextafter(a, np.float32(1.0))
        prob32 = np.array([[a, b]], np.float32)
        beta = metrics.choose_beta(prob32, np.array([[0.0, 1.0]]), np.ones((1, 2), bool), np.ones(1, bool))
        assert beta == float(a)
        np.testing.assert_array_equal(prob32 > np.float32(beta), [[False, True]])
    with pytest.raises(ValueError, match="object point"):
        metrics.choose_beta(prob, target, np.zeros_like(mask), valid)


def test_choose_beta_on_an_explicit_grid():
    _, prob, target, mask, valid = random_frames(6, levels=9)
    grid = [0.9, 0.05, 0.3, 0.5, 0.7, 0.2]
    scores = [loop_f1(*loop_scores(prob, target, mask, valid, g)) for g in grid]
    best = max(scores)
    want = min(g for g, s in zip(grid, scores) if s == best)
    assert metrics.choose_beta(prob, target, mask, valid, grid=grid) == want
    # Ties: 0.30 and 0.32 cut the same at 9 levels (values 0.25, 0.375): the smaller wins.
    assert metrics.choose_beta(prob, target, mask, valid, grid=[0.32, 0.30]) == 0.30
    exact = metrics.contact_f1(prob, target, mask, valid, metrics.choose_beta(prob, target, mask, valid))
    assert exact >= best  # the exact search matches or beats any grid
    with pytest.raises(ValueError, match="grid"):
        metrics.choose_beta(prob, target, mask, valid, grid=[])


@pytest.mark.parametrize("seed,beta", [(0, 0.5), (1, 0.25), (2, 1.0)])
def test_combined_mae_equals_loop(seed, beta):
    pred, prob, target, mask, valid = random_frames(seed)
    errors = []
    for i in loop_points(target, mask, valid, contact_only=False):
        estimate = float(pred[i]) if float(prob[i]) > beta else 0.0
        errors.append(abs(estimate - float(target[i])))
    assert metrics.combined_mae(pred, prob, target, mask, valid, beta) == pytest.approx(loop_mean(errors), rel=1e-12)
    assert math.isnan(metrics.combined_mae(pred, prob, target, np.zeros_like(mask), valid, beta))


def test_combined_mae_agrees_with_losses_combined_force():
    pred, prob, target, mask, valid = random_frames(7)
    logit = np.log(np.clip(prob, 1e-12, 1.0)) - np.log1p(-np.clip(prob, 0.0, 1.0 - 1e-12))
    beta = 0.5
    far = np.abs(prob - beta) > 1e-3  # stay clear of the cut, where float32 sigmoid may round
    mask = mask & far
    final = np.asarray(losses.combined_force(jnp.asarray(pred, jnp.float32), jnp.asarray(logit, jnp.float32), beta))
    selected = mask & valid[:, None]
    want = np.mean(np.abs(final[selected].astype(np.float64) - target[selected]))
    got = metrics.combined_mae(pred.astype(np.float32), prob, target, mask, valid, beta)
    assert got == pytest.approx(want, rel=1e-6)


def test_evaluate_predictions_bundles_every_metric():
    pred, prob, target, mask, valid = random_frames(8)
    beta = metrics.choose_beta(prob, target, mask, valid)
    both = metrics.evaluate_predictions(pred, prob, target, mask, valid, beta)
    assert both == {
        "frames": int(valid.sum()),
        "object_points": len(loop_points(target, mask, valid, False)),
        "contact_points": len(loop_points(target, mask, valid, True)),
        "mean_force": metrics.mean_contact_force(target, mask, valid),
        "force_mae": metrics.force_mae(pred, target, mask, valid),
        "relative_error": metrics.force_mae(pred, target, mask, valid) / metrics.mean_contact_force(target, mask, valid),
        "beta": beta,
        "f1": metrics.contact_f1(prob, target, mask, valid, beta),
        "precision": metrics.contact_scores(prob, target, mask, valid, beta)["precision"],
        "recall": metrics.contact_scores(prob, target, mask, valid, beta)["recall"],
        "combined_mae": metrics.combined_mae(pred, prob, target, mask, valid, beta),
    }
    json.dumps(both)
    counts = {"frames", "object_points", "contact_points", "mean_force"}
    force_only = metrics.evaluate_predictions(pred, None, target, mask, valid)
    assert set(force_only) == counts | {"force_mae", "relative_error"}
    contact_only = metrics.evaluate_predictions(None, jax.device_put(prob), target, mask, valid, beta)
    assert set(contact_only) == counts | {"beta", "f1", "precision", "recall"}
    assert contact_only["f1"] == both["f1"]
    assert metrics.evaluate_predictions(None, None, target, mask)["frames"] == len(valid)


def test_paper_reference():
    mae, f1 = metrics.paper_reference("force_mae"), metrics.paper_reference("f1")
    assert mae["GNN-S"] == {"dressing": 0.200, "bathing": 0.028, "dish washing": 0.064, "primitive shapes": 0.931}
    assert mae["Constant"]["primitive shapes"] == 1.367
    assert f1["PointNet++-S"]["dressing"] == 0.933 and f1["Neighbourhood"]["bathing"] == 0.844
    assert "primitive shapes" not in f1["MLP-A"]
    assert metrics.paper_reference("relative_error")["PointNet++-S"] == {"dressing": 0.331}
    mae["GNN-S"]["dressing"] = 0.0  # a copy: the constants stay
    assert metrics.paper_reference("force_mae")["GNN-S"]["dressing"] == 0.200
    with pytest.raises(ValueError, match="paper reports"):
        metrics.paper_reference("combined_mae")


def test_results_table_renders_the_paper_layout():
    rows = {
        "GNN-S": {"dressing": 0.2104, "bathing": 0.0312},
        "Constant": {"dressing": 0.5, "dish washing": {"force_mae": 0.12345, "f1": 0.9}},
        "Ours-X": {"bathing": math.nan},
    }
    columns = ["dressing", "bathing", "dish washing"]
    assert metrics.results_table(rows, columns, "force_mae") == (
        "| Force MAE (N) | dressing | bathing | dish washing |\n"
        "|---|---|---|---|\n"
        "| GNN-S | 0.210 | 0.031 | - |\n"
        "| Constant | 0.500 | - | 0.123 |\n"
        "| Ours-X | - | nan | - |"
    )
    reference = metrics.paper_reference("force_mae")
    assert metrics.results_table(rows, columns, "force_mae", digits=2, reference=reference) == (
        "| Force MAE (N) | dressing | bathing | dish washing |\n"
        "|---|---|---|---|\n"
        "| GNN-S | 0.21 (0.20) | 0.03 (0.03) | - (0.06) |\n"
        "| Constant | 0.50 (0.56) | - (0.06) | 0.12 (0.12) |\n"
        "| Ours-X | - | nan | - |"
    )
    assert metrics.results_table({"MLP-A": {"dressing": 0.8}}, ["dressing", "primitive shapes"], "f1",
                                 reference=metrics.paper_reference("f1")) == (
        "| Contact F1 | dressing | primitive shapes |\n"
        "|---|---|---|\n"
        "| MLP-A | 0.800 (0.788) | - |"
    )


def test_tables_of_millinewton_forces_keep_three_significant_digits():
    assert metrics.decimals_for([0.2, 0.0079, None, math.nan, 0.0]) == 5
    assert metrics.decimals_for([0.5, 0.93]) == 3
    assert metrics.decimals_for([12.5]) == 3
    assert metrics.decimals_for([]) == 3
    assert metrics.decimals_for([1e-15]) == 9
    rows = {"PointNet++-S": {"bathing": 0.0079013}, "Constant": {"bathing": 0.014147}}
    reference = metrics.paper_reference("force_mae")
    assert metrics.results_table(rows, ["bathing"], "force_mae", digits=None, reference=reference) == (
        "| Force MAE (N) | bathing |\n"
        "|---|---|\n"
        "| PointNet++-S | 0.00790 (0.02900) |\n"
        "| Constant | 0.01415 (0.05900) |"
    )


def test_results_json_is_serialisable():
    rows = {"GNN-S": {"dressing": np.float32(0.25), "bathing": math.nan},
            "Constant": {"dressing": {"force_mae": 0.5}}}
    got = metrics.results_json(rows, ["dressing", "bathing"], "force_mae",
                               reference=metrics.paper_reference("force_mae"))
    assert got == {
        "metric": "force_mae",
        "columns": ["dressing", "bathing"],
        "rows": {"GNN-S": {"dressing": 0.25, "bathing": None}, "Constant": {"dressing": 0.5, "bathing": None}},
        "reference": {"GNN-S": {"dressing": 0.200, "bathing": 0.028}, "Constant": {"dressing": 0.555, "bathing": 0.059}},
    }
    assert json.loads(json.dumps(got, allow_nan=False)) == got
