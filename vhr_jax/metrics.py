"""Evaluation metrics of the VHR paper over many frames: force MAE, contact F1, beta, tables.

The paper (Sec. V) reports the mean absolute force error over the ground-truth contact points
[N] and the contact F1 over the object points, with the contact threshold beta chosen on the
validation set for the best F1; the final estimate is the force where the contact probability
exceeds beta and 0 elsewhere (``losses.combined_force``).

Shape glossary: F frames, N points (the padded capacity), M selected points (all frames
together). Every metric takes host or JAX arrays, works on the host in NumPy and accumulates
in float64, so results are exact up to float64 rounding and do not depend on the device.
Inputs, in the order the functions take them:

- ``force_pred``: (F, N) predicted force [N].
- ``contact_prob``: (F, N) contact probability in [0, 1] (``jax.nn.sigmoid`` of a logit).
- ``target_force``: (F, N) force labels [N]; ground-truth contact where > 0.
- ``mask``: (F, N) bool, the real observed object points (``Prediction.valid``).
- ``valid``: (F,) bool, the frames to count (e.g. not overflowed); ``None`` counts them all.

"Contact points" are ``mask & target_force > 0`` in valid frames, "object points" are ``mask``
in valid frames.

Limitations:
  Probabilities are compared with beta in float64 (float32 inputs are widened exactly); a
  caller that thresholds float32 probabilities itself agrees for the betas of
  :func:`choose_beta`'s default rule, which are representable in the input's precision.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from vhr_jax.models.baselines import f1_score

#: Contact threshold used when none is given [-]: the sigmoid's natural cut. The paper's beta
#: comes from :func:`choose_beta` on validation data instead.
DEFAULT_BETA = 0.5

#: The paper's task columns, in its order.
TASK_COLUMNS = ("dressing", "bathing", "dish washing", "primitive shapes")

#: Header labels of :func:`results_table`, by metric key (other keys are shown as given).
METRIC_LABELS = {
    "force_mae": "Force MAE (N)",
    "f1": "Contact F1",
    "relative_error": "Relative force error",
    "combined_mae": "Combined MAE (N)",
    "precision": "Contact precision",
    "recall": "Contact recall",
}

#: Table cell for a missing value.
MISSING = "-"


def _row(*values):
    return dict(zip(TASK_COLUMNS, values))


# The paper's test-set tables (Tables I-IV), task columns as in TASK_COLUMNS; "Constant Force"
# and "Neighborhood" are spelled as this project names its baselines.
_PAPER = {
    "force_mae": {
        "GNN-S": _row(0.200, 0.028, 0.064, 0.931),
        "GNN-A": _row(0.192, 0.035, 0.063, 1.460),
        "PointNet++-S": _row(0.188, 0.029, 0.066, 1.073),
        "PointNet++-A": _row(0.189, 0.034, 0.065, 1.398),
        "MLP-S": _row(0.640, 0.057, 0.134, 1.503),
        "MLP-A": _row(0.696, 0.057, 0.122, 1.502),
        "Constant": _row(0.555, 0.059, 0.118, 1.367),
        "GNN-S-particle": _row(0.160, 0.026, 0.059, 0.622),
        "PointNet++-S-particle": _row(0.193, 0.029, 0.067, 0.734),
        "GNN-A-particle": _row(0.178, 0.030, 0.055, 1.444),
        "PointNet++-A-particle": _row(0.194, 0.034, 0.034, 1.431),
    },
    "f1": {
        "GNN-S": _row(0.888, 0.910, 0.955, 0.930),
        "GNN-A": _row(0.890, 0.912, 0.954, 0.872),
        "PointNet++-S": _row(0.933, 0.953, 0.956, 0.949),
        "PointNet++-A": _row(0.930, 0.946, 0.948, 0.866),
        "MLP-S": _row(0.790, 0.748, 0.902, 0.781),
        "MLP-A": {"dressing": 0.788, "bathing": 0.728, "dish washing": 0.888},
        "Neighbourhood": _row(0.740, 0.844, 0.873, 0.843),
        "GNN-S-particle": _row(0.944, 0.961, 0.970, 0.973),
        "PointNet++-S-particle": _row(0.932, 0.950, 0.954, 0.961),
        "GNN-A-particle": _row(0.945, 0.962, 0.970, 0.898),
        "PointNet++-A-particle": _row(0.932, 0.950, 0.954, 0.893),
    },
    # Sec. V-B gives the error relative to the mean ground-truth force only for the best
    # method of each task (as a fraction here, a percentage in the paper).
    "relative_error": {
        "PointNet++-S": {"dressing": 0.331},
        "GNN-S": {"bathing": 0.340, "primitive shapes": 0.68},
        "GNN-A": {"dish washing": 0.432},
    },
}


# --- selections -------------------------------------------------------------------------------


def object_points(mask, valid=None) -> np.ndarray:
    """(F, N) bool: the real object points of the counted frames.

    Args:
      mask: (F, N) bool real object points. valid: (F,) bool frames to count, or None (all).
    """
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (F, N) (frames, points), got shape {mask.shape}")
    if valid is None:
        return mask
    valid = np.asarray(valid, bool)
    if valid.shape != mask.shape[:1]:
        raise ValueError(f"valid must be (F,) = {mask.shape[:1]} for mask {mask.shape}, got {valid.shape}")
    return mask & valid[:, None]


def contact_points(target_force, mask, valid=None) -> np.ndarray:
    """(F, N) bool: the ground-truth contact points (force label > 0) among :func:`object_points`."""
    selected = object_points(mask, valid)
    return selected & (_values("target_force", target_force, selected.shape) > 0)


def _values(name: str, x, shape) -> np.ndarray:
    """``x`` as a float64 host array of ``shape``."""
    x = np.asarray(x, np.float64)
    if x.shape != shape:
        raise ValueError(f"{name} must have the mask's shape {shape}, got {x.shape}")
    return x


def _probabilities(contact_prob, selected: np.ndarray) -> np.ndarray:
    """(M,) the selected probabilities, float32 if given in float32 else float64; checked in [0, 1]."""
    p = np.asarray(contact_prob)
    if p.shape != selected.shape:
        raise ValueError(f"contact_prob must have the mask's shape {selected.shape}, got {p.shape}")
    p = p[selected].astype(np.float32 if p.dtype == np.float32 else np.float64)
    if not np.all((p >= 0) & (p <= 1)):  # NaN fails too: it would silently count as "no contact"
        raise ValueError("contact_prob must be finite probabilities in [0, 1] at the object points")
    return p


def _mean(x: np.ndarray) -> float:
    """Mean of a 1-d float64 array; NaN if it is empty."""
    return float(np.mean(x)) if x.size else math.nan


# --- force ------------------------------------------------------------------------------------


def force_mae(force_pred, target_force, mask, valid=None) -> float:
    """Mean absolute force error over the ground-truth contact points [N] (the paper's MAE).

    Args:
      force_pred: (F, N) predicted force [N]. target_force: (F, N) labels [N].
      mask: (F, N) bool real object points. valid: (F,) bool frames to count, or None (all).

    Returns:
      mean |force_pred - target_force| over ``mask & target_force > 0`` of valid frames; NaN
      when there is no such point (a score of 0 would claim a perfect model).
    """
    contact = contact_points(target_force, mask, valid)
    error = _values("force_pred", force_pred, contact.shape) - np.asarray(target_force, np.float64)
    return _mean(np.abs(error[contact]))


def mean_contact_force(target_force, mask, valid=None) -> float:
    """Mean ground-truth force over the contact points [N]; NaN when there is none."""
    contact = contact_points(target_force, mask, valid)
    return _mean(np.asarray(target_force, np.float64)[contact])


def relative_error(mae: float, mean_force: float) -> float:
    """``mae / mean_force`` [-], the paper's "percentage of error" as a fraction.

    NaN unless ``mean_force`` is positive (no contact point, so nothing to relate to).
    """
    mae, mean_force = float(mae), float(mean_force)
    return mae / mean_force if mean_force > 0 else math.nan


# --- contact ----------------------------------------------------------------------------------


def contact_scores(contact_prob, target_force, mask, valid=None, beta: float = DEFAULT_BETA) -> dict:
    """Contact F1, precision and recall over the object points of valid frames.

    A point is predicted in contact where ``contact_prob > beta`` and is in contact where its
    force label is > 0. Empty ratios follow ``baselines.f1_score``: precision is 1 when nothing
    is predicted, recall is 1 when nothing is in contact, F1 is 1 when both are empty. With no
    object point at all there is nothing to score and f1, precision and recall are NaN.

    Args:
      contact_prob: (F, N) probabilities in [0, 1]. target_force: (F, N) labels [N].
      mask: (F, N) bool. valid: (F,) bool or None. beta: decision threshold [-].

    Returns:
      ``{"f1", "precision", "recall"}`` floats and ``{"tp", "fp", "fn"}`` ints.
    """
    selected = object_points(mask, valid)
    predicted = _probabilities(contact_prob, selected).astype(np.float64) > float(beta)
    actual = _values("target_force", target_force, selected.shape)[selected] > 0
    tp = int(np.sum(predicted & actual))
    fp = int(np.sum(predicted & ~actual))
    fn = int(np.sum(~predicted & actual))
    if not selected.any():
        f1 = precision = recall = math.nan
    else:
        f1 = f1_score(predicted, actual)
        precision = tp / (tp + fp) if tp + fp else 1.0
        recall = tp / (tp + fn) if tp + fn else 1.0
    return {"f1": f1, "precision": precision, "recall": recall, "tp": tp, "fp": fp, "fn": fn}


def contact_f1(contact_prob, target_force, mask, valid=None, beta: float = DEFAULT_BETA) -> float:
    """Contact F1 at ``beta`` over the object points of valid frames (see :func:`contact_scores`)."""
    return contact_scores(contact_prob, target_force, mask, valid, beta)["f1"]


def _f1_of_counts(tp: np.ndarray, predicted: np.ndarray, actual: int) -> np.ndarray:
    """F1 = 2 tp / (predicted + actual), 1 where both are 0 (as ``baselines.f1_score``)."""
    denom = predicted + actual
    return np.where(denom == 0, 1.0, 2.0 * tp / np.maximum(denom, 1))


def choose_beta(contact_prob, target_force, mask, valid=None, grid=None) -> float:
    """The contact threshold with the best F1 (the paper picks it on the validation set).

    Default (``grid=None``), exact: the M selected probabilities have K distinct values
    u_1 > ... > u_K, and the only predictions ``prob > beta`` can make are the K + 1 cuts
    "the k largest distinct values are contact" (k = 0..K). F1 is evaluated at every cut with
    cumulative sums (O(M log M)); the best cut is returned as a threshold that reproduces it:

    - 0 < k < K: the midpoint of u_{k+1} and u_k, computed in the probabilities' precision
      (float32 input stays float32, so a float32 comparison gives the same cut); u_{k+1}
      itself when the two are adjacent floats and the midpoint rounds onto u_k.
    - k = K (everything is contact): u_K / 2, or the float just below u_K when that is not
      below it (u_K = 0 gives a tiny negative beta).
    - k = 0 (nothing is contact): u_1.

    Ties go to the smallest beta (the cut predicting the most contact).

    With an explicit ``grid``: the grid value with the best F1 of ``prob > beta`` (compared in
    float64), ties again to the smallest value.

    Args:
      contact_prob: (F, N) probabilities in [0, 1]. target_force: (F, N) labels [N].
      mask: (F, N) bool. valid: (F,) bool or None. grid: candidate thresholds, or None.

    Returns:
      beta [-] as a Python float.

    Raises:
      ValueError: no object point in the valid frames, or an empty or non-finite grid.
    """
    selected = object_points(mask, valid)
    p = _probabilities(contact_prob, selected)
    actual = _values("target_force", target_force, selected.shape)[selected] > 0
    if p.size == 0:
        raise ValueError("choose_beta needs at least one object point in the valid frames")
    positives = int(actual.sum())
    if grid is not None:
        grid = np.asarray(grid, np.float64).ravel()
        if grid.size == 0 or not np.all(np.isfinite(grid)):
            raise ValueError(f"grid must be a non-empty set of finite thresholds, got {grid}")
        p = p.astype(np.float64)
        # Counts of prob > g: what lies right of g in the sorted probabilities.
        predicted = p.size - np.searchsorted(np.sort(p), grid, side="right")
        tp = positives - np.searchsorted(np.sort(p[actual]), grid, side="right")
        f1 = _f1_of_counts(tp, predicted, positives)
        best = f1 == f1.max()
        return float(grid[best].min())

    values, inverse = np.unique(p, return_inverse=True)  # ascending u_K .. u_1
    inverse = inverse.ravel()
    count = np.bincount(inverse, minlength=values.size)[::-1]  # per distinct value, descending
    hits = np.bincount(inverse[actual], minlength=values.size)[::-1]
    predicted = np.concatenate([[0], np.cumsum(count)])  # cut k predicts the k largest values
    tp = np.concatenate([[0], np.cumsum(hits)])
    f1 = _f1_of_counts(tp, predicted, positives)
    k = int(np.flatnonzero(f1 == f1.max())[-1])  # the largest k: the smallest beta
    descending = values[::-1]
    if k == 0:
        beta = descending[0]
    elif k == values.size:
        lowest = descending[-1]
        beta = lowest * lowest.dtype.type(0.5)
        if not beta < lowest:
            beta = np.nextafter(lowest, lowest.dtype.type(-np.inf))
    else:
        below, above = descending[k], descending[k - 1]
        beta = (below + above) * below.dtype.type(0.5)
        if not beta < above:
            beta = below
    return float(beta)


# --- combined ---------------------------------------------------------------------------------


def combined_mae(force_pred, contact_prob, target_force, mask, valid=None, beta: float = DEFAULT_BETA) -> float:
    """MAE of the paper's final estimate over ALL object points of valid frames [N].

    The estimate is ``force_pred`` where ``contact_prob > beta`` and 0 elsewhere, as
    ``losses.combined_force`` does from logits; here it is compared with the labels at every
    object point, in contact or not. NaN when there is no object point.

    Args:
      force_pred: (F, N) [N]. contact_prob: (F, N) in [0, 1]. target_force: (F, N) [N].
      mask: (F, N) bool. valid: (F,) bool or None. beta: decision threshold [-].
    """
    selected = object_points(mask, valid)
    in_contact = _probabilities(contact_prob, selected).astype(np.float64) > float(beta)
    force = _values("force_pred", force_pred, selected.shape)[selected]
    estimate = np.where(in_contact, force, 0.0)
    return _mean(np.abs(estimate - _values("target_force", target_force, selected.shape)[selected]))


def evaluate_predictions(force_pred, contact_prob, target_force, mask, valid=None,
                         beta: float = DEFAULT_BETA) -> dict:
    """Every metric of a model's predictions over many frames.

    Either prediction may be None (a force-only or a contact-only model); the result then
    omits what needs it. ``beta`` should come from :func:`choose_beta` on validation data.

    Args:
      force_pred: (F, N) force [N] or None. contact_prob: (F, N) probabilities or None.
      target_force: (F, N) labels [N]. mask: (F, N) bool. valid: (F,) bool or None.
      beta: contact threshold [-] (used only with ``contact_prob``).

    Returns:
      Always ``frames`` (valid frames), ``object_points``, ``contact_points`` (ints) and
      ``mean_force`` [N]; with ``force_pred``: ``force_mae`` [N] and ``relative_error`` [-];
      with ``contact_prob``: ``beta``, ``f1``, ``precision``, ``recall``; with both:
      ``combined_mae`` [N]. Plain Python numbers; NaN where there is nothing to average.
    """
    selected = object_points(mask, valid)
    frames = selected.shape[0] if valid is None else int(np.sum(np.asarray(valid, bool)))
    mean_force = mean_contact_force(target_force, mask, valid)
    result = {
        "frames": frames,
        "object_points": int(selected.sum()),
        "contact_points": int(contact_points(target_force, mask, valid).sum()),
        "mean_force": mean_force,
    }
    if force_pred is not None:
        result["force_mae"] = force_mae(force_pred, target_force, mask, valid)
        result["relative_error"] = relative_error(result["force_mae"], mean_force)
    if contact_prob is not None:
        scores = contact_scores(contact_prob, target_force, mask, valid, beta)
        result["beta"] = float(beta)
        result.update({key: scores[key] for key in ("f1", "precision", "recall")})
    if force_pred is not None and contact_prob is not None:
        result["combined_mae"] = combined_mae(force_pred, contact_prob, target_force, mask, valid, beta)
    return result


# --- tables -----------------------------------------------------------------------------------


def paper_reference(metric: str) -> dict[str, dict[str, float]]:
    """The paper's own test-set numbers for ``metric``: ``{model: {task: value}}``.

    ``"force_mae"`` [N] and ``"f1"`` are the paper's full tables (with its ``-particle``
    rows); ``"relative_error"`` [-] has only the best model of each task. A cell the paper
    leaves empty (MLP-A F1 on primitive shapes) is absent. Returns a fresh copy.
    """
    if metric not in _PAPER:
        raise ValueError(f"the paper reports {sorted(_PAPER)}, not {metric!r}")
    return {model: dict(cells) for model, cells in _PAPER[metric].items()}


def _cell_value(rows: Mapping, model: str, column: str, metric: str) -> float | None:
    """The value of one cell: a number, or ``metric`` of an :func:`evaluate_predictions` dict."""
    value = rows.get(model, {}).get(column)
    if isinstance(value, Mapping):
        value = value.get(metric)
    return None if value is None else float(value)


def decimals_for(values, significant: int = 3, minimum: int = 3, maximum: int = 9) -> int:
    """Decimals that show the smallest nonzero finite magnitude of `values` to `significant` digits.

    None, zero and non-finite values are ignored; the result is clipped to [minimum, maximum].
    ``decimals_for([0.2, 0.0079]) == 5`` (0.00790), ``decimals_for([0.5, 0.93]) == 3``.
    """
    magnitudes = [abs(v) for v in values if v is not None and math.isfinite(v) and v != 0]
    if not magnitudes:
        return minimum
    needed = significant - 1 - math.floor(math.log10(min(magnitudes)))
    return int(min(max(needed, minimum), maximum))


def results_table(rows: Mapping[str, Mapping[str, float]], columns: Sequence[str], metric: str,
                  digits: int | None = 3, *,
                  reference: Mapping[str, Mapping[str, float]] | None = None) -> str:
    """A Markdown table in the paper's layout: a row per model, a column per task.

    Args:
      rows: ``{model: {task: value}}``; a value may also be an :func:`evaluate_predictions`
        dict, from which ``metric`` is taken. Rows keep their order.
      columns: the task columns, in order (the paper's: ``TASK_COLUMNS``).
      metric: the metric shown; names the top-left cell (``METRIC_LABELS``).
      digits: decimals of every number; None: :func:`decimals_for` ours (at least 3), so that
        forces of a few millinewtons keep three significant digits.
      reference: ``{model: {task: value}}`` shown in parentheses after ours, e.g.
        ``paper_reference(metric)``: a cell reads ``"0.031 (0.028)"``.

    Returns:
      The table, one line per row, ending without a newline; ``"-"`` for a missing value.
    """

    if digits is None:
        digits = decimals_for([_cell_value(rows, m, c, metric) for m in rows for c in columns])

    def text(value: float | None) -> str:
        return MISSING if value is None else f"{value:.{digits}f}"

    lines = [
        "| " + " | ".join([METRIC_LABELS.get(metric, metric), *columns]) + " |",
        "|" + "---|" * (len(columns) + 1),
    ]
    for model in rows:
        cells = []
        for column in columns:
            cell = text(_cell_value(rows, model, column, metric))
            if reference is not None:
                paper = _cell_value(reference, model, column, metric)
                if paper is not None:
                    cell += f" ({text(paper)})"
            cells.append(cell)
        lines.append("| " + " | ".join([model, *cells]) + " |")
    return "\n".join(lines)


def _json_number(value: float | None) -> float | None:
    """JSON has no NaN or infinity: they become None, like a missing value."""
    return value if value is not None and math.isfinite(value) else None


def results_json(rows: Mapping[str, Mapping[str, float]], columns: Sequence[str], metric: str, *,
                 reference: Mapping[str, Mapping[str, float]] | None = None) -> dict:
    """The data of :func:`results_table` as a JSON-serialisable dict (``json.dumps`` works).

    Returns:
      ``{"metric", "columns", "rows": {model: {task: float | None}}}`` and, with a
      ``reference``, ``"reference"`` in the same form for the same models; missing and
      non-finite values are None.
    """

    def table(source: Mapping) -> dict:
        return {model: {column: _json_number(_cell_value(source, model, column, metric)) for column in columns}
                for model in rows}

    result = {"metric": metric, "columns": list(columns), "rows": table(rows)}
    if reference is not None:
        result["reference"] = table(reference)
    return result
