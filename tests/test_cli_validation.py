"""Every command refuses an out-of-range option (or a missing or wrong input) with exit code 2 and a one-line
message naming it, before it creates its output directory or writes any file (issue 21, parts 3 and 4).

Each case runs ``pipeline.cli.main`` in-process and must fail during validation: a case that got as far as
real work (LIBERO, a simulation, training) would mean a check is missing, and would make this module slow.
"""

from __future__ import annotations

import json
import os

import pytest
from stage_fakes import recording_launcher

from pipeline import cli

# (command line with {out} for the output directory and {tmp} for the test's folder, text the message must hold)
RUN = ["run", "--suite", "libero_object", "--out", "{out}"]
DEMOS = ["demos", "--suite", "libero_object", "--out", "{out}"]
PRETRAIN = ["pretrain", "--data", "{tmp}/demos", "--out", "{out}"]
ENCODE = ["encode", "--kind", "backbone", "--preset", "cpu", "--data", "{tmp}/demos", "--store", "{out}"]
LIFELONG = [
    "lifelong",
    "--store",
    "{tmp}/s.zarr",
    "--checkpoint",
    "{tmp}/p.pt",
    "--algo",
    "mlr",
    "--out",
    "{out}",
]
EVAL = ["eval", "--checkpoint", "{tmp}/policy.pt", "--suite", "libero_object", "--out", "{out}"]
SIMILARITY = ["similarity", "--store", "{tmp}/s.zarr", "--new-tasks", "1", "--parquet", "{out}"]
REPORT = ["report", "{tmp}/run", "--out", "{out}"]

CASES = [
    # pipeline run: the settings file is written only once every setting is known good
    (RUN[:1] + ["--algos", "sequential,foo"] + RUN[1:], "--algos"),
    (["run", "--suite", "libero_foo", "--out", "{out}"], "--suite"),
    (RUN + ["--preset", "gpu"], "--preset"),
    (RUN + ["--workers", "0"], "--workers"),
    (RUN + ["--episodes", "-1"], "--episodes"),
    (RUN + ["--episodes", "0"], "--episodes"),
    (RUN + ["--seeds", "-1"], "--seeds"),
    (RUN + ["--demos-base", "0"], "--demos-base"),
    (RUN + ["--demos-lifelong", "-1"], "--demos-lifelong"),
    (RUN + ["--max-steps", "0"], "--max-steps"),
    (RUN + ["--pretrain-epochs", "0"], "--pretrain-epochs"),
    (RUN + ["--lifelong-epochs", "-3"], "--lifelong-epochs"),
    (RUN + ["--stages", "0"], "--stages"),
    (RUN + ["--scale", "comparison", "--replay-share", "1.5"], "--replay-share"),
    (RUN + ["--replay-share", "0.4"], "--replay-share"),  # the hour scale's pooled batches would ignore it
    (RUN + ["--data", "{tmp}/demos", "--stages", "99"], "--stages"),
    (RUN + ["--data", "{tmp}/missing"], "--data"),
    (RUN + ["--clip", "/models/clip"], "--clip"),
    # pipeline demos
    (["demos", "--suite", "libero_foo", "--out", "{out}"], "--suite"),
    (DEMOS + ["--per-task", "0"], "--per-task"),
    (DEMOS + ["--per-task-lifelong", "-2"], "--per-task-lifelong"),
    (DEMOS + ["--workers", "0"], "--workers"),
    (DEMOS + ["--seed", "-1"], "--seed"),
    (DEMOS + ["--init-offset", "-1"], "--init-offset"),
    (DEMOS + ["--max-steps", "0"], "--max-steps"),
    (DEMOS + ["--multisamples", "-1"], "--multisamples"),
    (DEMOS + ["--push-rate", "1.5"], "--push-rate"),
    (DEMOS + ["--push-rate", "-0.1"], "--push-rate"),
    (DEMOS + ["--push-magnitude", "0"], "--push-magnitude"),
    # pipeline pretrain (PolicyConfig's checks name the option beside the field)
    (PRETRAIN + ["--epochs", "0"], "--epochs"),
    (PRETRAIN + ["--batch-size", "0"], "--batch-size"),
    (PRETRAIN + ["--seed", "-1"], "--seed"),
    (PRETRAIN + ["--max-windows", "-1"], "--max-windows"),
    (PRETRAIN + ["--proprio-noise", "-0.5"], "--proprio-noise"),
    (PRETRAIN + ["--gripper-switch-weight", "0"], "--gripper-switch-weight"),
    (PRETRAIN + ["--feature-block", "99"], "--feature-block"),
    (PRETRAIN + ["--state-inputs", "joints"], "--state-inputs"),
    (PRETRAIN + ["--text-lora-rank", "-1"], "--text-lora-rank"),
    (PRETRAIN + ["--threads", "0"], "--threads"),
    (PRETRAIN + ["--workers", "-1"], "--workers"),
    (PRETRAIN + ["--preset", "gpu"], "--preset"),
    (PRETRAIN + ["--suite", "libero_foo"], "--suite"),
    # pipeline encode
    (ENCODE + ["--workers", "-1"], "--workers"),
    (ENCODE + ["--batch", "0"], "--batch"),
    (ENCODE + ["--torch-threads", "0"], "--torch-threads"),
    (ENCODE + ["--demos-base", "0"], "--demos-base"),
    (ENCODE + ["--demos-lifelong", "-1"], "--demos-lifelong"),
    (ENCODE + ["--suite", "libero_foo"], "--suite"),
    (["encode", "--kind", "latents", "--data", "{tmp}/demos", "--store", "{out}"], "--checkpoint"),
    # pipeline lifelong
    (LIFELONG + ["--epochs", "0"], "--epochs"),
    (LIFELONG + ["--batch-size", "0"], "--batch-size"),
    (LIFELONG + ["--lr", "-1"], "--lr"),
    (LIFELONG + ["--lr", "0"], "--lr"),
    (LIFELONG + ["--seed", "-1"], "--seed"),
    (LIFELONG + ["--replay-p", "0"], "--replay-p"),
    (LIFELONG + ["--replay-p", "1.5"], "--replay-p"),
    (LIFELONG + ["--replay-share", "0"], "--replay-share"),
    (LIFELONG + ["--replay-share", "1"], "--replay-share"),
    (LIFELONG + ["--gripper-hold-steps", "-1"], "--gripper-hold-steps"),
    (LIFELONG + ["--gripper-hold-weight", "0"], "--gripper-hold-weight"),
    (LIFELONG + ["--alpha", "-1"], "--alpha"),
    (LIFELONG + ["--lam", "-5"], "--lam"),
    (LIFELONG + ["--pair-proportion", "7"], "--pair-proportion"),
    (LIFELONG + ["--pair-proportion", "0"], "--pair-proportion"),
    (LIFELONG + ["--modalities", ","], "--modalities"),
    (LIFELONG + ["--threads", "0"], "--threads"),
    (LIFELONG + ["--stages", "0"], "--stages"),
    (LIFELONG + ["--preset", "gpu"], "--preset"),
    (["lifelong", "--store", "s", "--checkpoint", "p", "--algo", "foo", "--out", "{out}"], "--algo"),
    (LIFELONG + ["--suite", "libero_foo"], "--suite"),
    (LIFELONG, "--checkpoint: no such file"),
    (LIFELONG + ["--data", "{tmp}/missing"], "--data"),
    # pipeline eval
    (EVAL + ["--episodes", "0"], "--episodes"),
    (EVAL + ["--episodes", "-1"], "--episodes"),
    (EVAL + ["--workers", "0"], "--workers"),
    (EVAL + ["--batch", "0"], "--batch"),
    (EVAL + ["--env-cache", "0"], "--env-cache"),
    (EVAL + ["--max-steps", "0"], "--max-steps"),
    (EVAL + ["--seed", "-1"], "--seed"),
    (["eval", "--checkpoint", "{tmp}/policy.pt", "--suite", "libero_foo", "--out", "{out}"], "--suite"),
    (
        ["eval", "--checkpoint", "{tmp}/missing.pt", "--suite", "libero_object", "--out", "{out}"],
        "--checkpoint",
    ),
    (EVAL, "not a policy checkpoint"),  # {tmp}/policy.pt is a text file
    (["eval", "--run", "{tmp}/run", "--out", "{out}"], "not a lifelong run directory"),
    # pipeline similarity (the proportion before the store is opened)
    (SIMILARITY + ["--proportion", "1.5"], "--proportion"),
    (SIMILARITY + ["--proportion", "0"], "--proportion"),
    (SIMILARITY + ["--proportion", "-0.5"], "--proportion"),
    # pipeline report
    (REPORT + ["--umap-stage", "0"], "--umap-stage"),
    (REPORT + ["--umap-per-task", "0"], "--umap-per-task"),
    (REPORT + ["--seed", "-1"], "--seed"),
    # pipeline metrics: a success matrix holds rates in [0, 1]
    (["metrics", "{tmp}/rate_high.json"], "r[0][0] = 1.5"),
    (["metrics", "{tmp}/rate_low.json"], "r[1][0] = -0.25"),
    (["metrics", "{tmp}/missing.json"], "no such file"),
    # pipeline migrate: a run directory, store or checkpoint, or a directory holding them
    (["migrate", "{out}"], "no such file or directory"),
    (["migrate", "{tmp}/demos"], "no lifelong run directory"),
]


def _case_id(case: tuple[list[str], str]) -> str:
    argv, _ = case
    return " ".join(a for a in argv if "{" not in a)


@pytest.fixture
def inputs(tmp_path):
    """A folder with what the commands' inputs name: an empty demo directory, a text file named like a
    checkpoint, a run directory without run.json and success matrices with rates out of range."""
    (tmp_path / "demos").mkdir()
    (tmp_path / "run").mkdir()
    (tmp_path / "policy.pt").write_text("not a checkpoint\n")
    (tmp_path / "rate_high.json").write_text(json.dumps({"r": [[1.5]]}))
    (tmp_path / "rate_low.json").write_text(json.dumps({"r": [[0.5, None], [-0.25, 0.5]]}))
    return tmp_path


@pytest.mark.parametrize("argv, option", CASES, ids=[_case_id(c) for c in CASES])
def test_bad_option_exits_2_naming_it_and_writes_nothing(inputs, capsys, argv, option):
    out = inputs / "out"
    before = sorted(p.name for p in inputs.iterdir())
    code = cli.main([a.format(out=out, tmp=inputs) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    message = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(message) == 1 and option in message[0], err
    assert "weights_only" not in err and "Traceback" not in err
    assert not out.exists(), f"{out} was created"
    assert sorted(p.name for p in inputs.iterdir()) == before


def test_refused_run_leaves_an_existing_out_untouched_and_the_corrected_command_is_not_blocked(
    tmp_path, capsys
):
    """A refused `pipeline run` writes no run_config.json: the same OUT then takes the corrected command."""
    from pipeline.run import RunConfig, run_pipeline

    out = tmp_path / "out"
    assert cli.main(["run", "--algos", "sequential,foo", "--out", str(out)]) == 2
    assert cli.main(["run", "--workers", "0", "--out", str(out)]) == 2
    assert not out.exists()
    out.mkdir()
    (out / "notes.txt").write_text("kept")
    assert cli.main(["run", "--episodes", "-1", "--out", str(out)]) == 2
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert "--episodes must be >= 1, got -1" in capsys.readouterr().err
    stages = []
    run_pipeline(
        RunConfig(out=str(out), algos=("mlr",), data=str(tmp_path)), launch=recording_launcher(stages)
    )
    assert stages[0][0] == "pretrain" and (out / "run_config.json").is_file()


def test_progress_bars_of_hugging_face_loaders_are_off_when_the_log_is_not_a_terminal(tmp_path, monkeypatch):
    """transformers draws a "Loading weights" bar per model load; into a log file (a `pipeline run` stage, a
    worker) it is noise, so the CLI turns huggingface_hub's bars off before any command imports them."""
    monkeypatch.delenv("HF_HUB_DISABLE_PROGRESS_BARS", raising=False)
    assert cli.main(["metrics", str(tmp_path / "missing.json")]) == 2  # pytest's stderr is not a terminal
    assert os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] == "1"
