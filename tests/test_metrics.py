"""FWT / NBT / AUC against hand-computed matrices, the paper's literal formulas, and the `pipeline metrics` CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from eval.metrics import MatrixError, compute_metrics, mean_std, metrics_of_file
from featurestore.errors import InputError
from pipeline.cli import main as cli_main

FORGETTING = [
    [0.8, None, None],
    [0.6, 0.9, None],
    [0.4, 0.7, 1.0],
]


def test_matrix_with_forgetting_hand_computed():
    m = compute_metrics(FORGETTING)
    # FWT = (0.8 + 0.9 + 1.0) / 3
    assert m.fwt == pytest.approx(0.9)
    # NBT_1 = ((0.8-0.6) + (0.8-0.4)) / 2 = 0.3, NBT_2 = 0.9-0.7 = 0.2, NBT = 0.25
    assert m.nbt_per_task[:2] == pytest.approx((0.3, 0.2))
    assert m.nbt_per_task[2] is None
    assert m.nbt == pytest.approx(0.25)
    # AUC_1 = 1.8/3 = 0.6, AUC_2 = 1.6/2 = 0.8, AUC_3 = 1.0, AUC = 0.8
    assert m.auc_per_task == pytest.approx((0.6, 0.8, 1.0))
    assert m.auc == pytest.approx(0.8)


def test_single_task_nbt_is_undefined():
    m = compute_metrics([[0.7]])
    assert m.fwt == pytest.approx(0.7)
    assert m.auc == pytest.approx(0.7)
    assert math.isnan(m.nbt)
    assert m.summary() == {"fwt": pytest.approx(0.7), "nbt": None, "auc": pytest.approx(0.7)}


def test_no_forgetting_and_backward_transfer():
    assert compute_metrics([[1.0, 0.0], [1.0, 1.0]]).nbt == pytest.approx(0.0)
    # a task that improves later gives negative NBT (positive backward transfer)
    assert compute_metrics([[0.2, 0.0], [0.6, 0.5]]).nbt == pytest.approx(-0.4)


def test_upper_triangle_ignored_and_units_kept():
    a = compute_metrics([[80.0, 5.0, 7.0], [60.0, 90.0, 3.0], [40.0, 70.0, 100.0]])
    b = compute_metrics(FORGETTING)
    assert (a.fwt, a.nbt, a.auc) == pytest.approx((100 * b.fwt, 100 * b.nbt, 100 * b.auc))


def test_stages_with_several_tasks():
    r = [[0.5, 0.7, None, None], [0.3, 0.6, 0.9, 0.8]]
    m = compute_metrics(r, stage_of_task=[0, 0, 1, 1])
    assert m.fwt == pytest.approx((0.5 + 0.7 + 0.9 + 0.8) / 4)
    assert m.nbt == pytest.approx((0.2 + 0.1) / 2)
    assert m.auc == pytest.approx((0.4 + 0.65 + 0.9 + 0.8) / 4)


def _paper_literal(r: np.ndarray) -> tuple[float, float, float]:
    """Sec. 4 of the paper, 1-indexed loops, written independently of eval.metrics."""
    M = r.shape[0]
    R = lambda i, j: r[i - 1, j - 1]  # noqa: E731
    fwt = sum(R(m, m) for m in range(1, M + 1)) / M
    nbt_m = [sum(R(m, m) - R(q, m) for q in range(m + 1, M + 1)) / (M - m) for m in range(1, M)]
    nbt = sum(nbt_m) / (M - 1) if M > 1 else math.nan
    auc_m = [(R(m, m) + sum(R(q, m) for q in range(m + 1, M + 1))) / (M - m + 1) for m in range(1, M + 1)]
    return fwt, nbt, sum(auc_m) / M


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 6).flatmap(lambda n: st.lists(st.floats(0, 1), min_size=n * n, max_size=n * n)))
def test_matches_paper_formulas(values):
    n = int(round(math.sqrt(len(values))))
    r = np.array(values).reshape(n, n)
    m = compute_metrics(r)
    assert (m.fwt, m.nbt, m.auc) == pytest.approx(_paper_literal(r))


@pytest.mark.parametrize(
    ("r", "stages", "message"),
    [
        ([[0.5, 0.1]], None, "expected square"),
        ([[0.5], [0.4, 0.3]], None, "lengths"),
        ([[0.5, None], [None, 0.3]], None, r"r\[1\]\[0\]"),
        ([[0.5, None], ["x", 0.3]], None, r"r\[1\]\[0\]"),
        ([[float("nan"), None], [0.2, 0.3]], None, "finite"),
        ([], None, "non-empty"),
        ([[0.5, 0.1]], [0, 3], "outside"),
    ],
)
def test_bad_matrices_raise_input_error(r, stages, message):
    with pytest.raises(MatrixError, match=message) as err:
        compute_metrics(r, stages)
    assert isinstance(err.value, InputError)


def _write(tmp_path, doc) -> str:
    path = tmp_path / "matrix.json"
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return str(path)


def test_cli_json_and_table(tmp_path, capsys):
    path = _write(tmp_path, {"r": FORGETTING, "tasks": ["butter", "milk", "pudding"]})
    assert cli_main(["metrics", path, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == {"fwt": pytest.approx(0.9), "nbt": pytest.approx(0.25), "auc": pytest.approx(0.8)}
    assert cli_main(["metrics", path]) == 0
    table = capsys.readouterr().out
    assert "milk" in table and "mean" in table and "NBT %" in table
    assert "25.0" in table.splitlines()[-1]  # the mean NBT, in percent as eval and report print it


def test_cli_single_task_prints_null(tmp_path, capsys):
    assert cli_main(["metrics", _write(tmp_path, {"r": [[1.0]]}), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["nbt"] is None


def test_cli_stages_key(tmp_path, capsys):
    doc = {"r": [[0.5, 0.7, None, None], [0.3, 0.6, 0.9, 0.8]], "stages": [[0, 1], [2, 3]]}
    assert cli_main(["metrics", _write(tmp_path, doc), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["nbt"] == pytest.approx(0.15)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"matrix": [[1.0]]}, "missing key 'r'"),
        ({"r": [[1.0, 0.0]]}, "expected square"),
        ("{not json", "not valid JSON"),
        ({"r": [[1.0, None], [0.5, 1.0]], "tasks": ["a"]}, "'tasks'"),
        ({"r": [[1.0, None], [0.5, 1.0]], "stages": [[0], [0]]}, "repeated"),
        ({"r": [[1.0, None], [-0.4, 1.0]]}, "r[1][0] = -0.4 is not a success rate in [0, 1]"),
        ({"r": [[1.5]]}, "r[0][0] = 1.5 is not a success rate"),
    ],
)
def test_cli_bad_input_names_file(tmp_path, capsys, doc, message):
    path = _write(tmp_path, doc)
    assert cli_main(["metrics", path]) == 2
    err = capsys.readouterr().err
    assert message in err and path in err
    with pytest.raises(MatrixError):
        metrics_of_file(path)


def test_cli_missing_file(tmp_path, capsys):
    assert cli_main(["metrics", str(tmp_path / "nope.json")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_mean_std_skips_undefined():
    assert mean_std([0.2, 0.4, math.nan]) == pytest.approx((0.3, 0.1))
    assert all(math.isnan(x) for x in mean_std([math.nan]))
