"""Which pretrained front each evaluated lifelong run sits on (its run.json's ``pretrain_checkpoint``): one
front under every seed, or one per seed (``pipeline run --fronts``), so that a report says whether its spread over
seeds includes the front's; and for each front what the start-fit gate read (``train.pretrain_attempts``), with
the seeds it set aside before it."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

from eval.labels import suite_title
from eval.run_result import RunResult


def fronts_by_suite(results: list[RunResult]) -> dict[str, dict[int, list[str]]]:
    """Per suite, per seed: the distinct pretrained checkpoints that seed's runs were trained from (a run without
    its run.json, e.g. a success matrix copied on its own, is left out)."""
    found: dict[str, dict[int, set[str]]] = defaultdict(lambda: defaultdict(set))
    for res in results:
        meta = res.path / "run.json"
        if meta.is_file():
            found[res.suite][res.seed].add(str(json.loads(meta.read_text())["pretrain_checkpoint"]))
    return {
        suite: {seed: sorted(ckpts) for seed, ckpts in sorted(by_seed.items())}
        for suite, by_seed in found.items()
    }


def fronts_markdown(fronts: dict[str, dict[int, list[str]]]) -> list[str]:
    """One line per suite: a shared front, one front per seed, or which seeds share which."""
    lines = []
    for suite, by_seed in fronts.items():
        every = sorted({c for ckpts in by_seed.values() for c in ckpts})
        if len(every) == 1:
            how = f"one front under every seed ({_name(every[0])}): the spread over seeds leaves the front's out"
        elif all(len(c) == 1 for c in by_seed.values()) and len(every) == len(by_seed):
            how = f"one front per seed ({len(every)} fronts): the spread over seeds includes the front's"
        else:
            listed = "; ".join(f"seed {s}: {', '.join(map(_name, c))}" for s, c in by_seed.items())
            how = f"fronts mixed across seeds ({listed})"
        lines.append(f"Pretrained fronts, {suite_title(suite)}: {how}.")
        lines += [f"- {_name(c)}: {gate}." for c in every if (gate := gate_summary(Path(c)))]
    return lines


def gate_summary(checkpoint: Path) -> str:
    """What the start-fit gate recorded beside ``checkpoint`` (empty when it did not run there)."""
    from train.pretrain_attempts import RECORD_NAME

    record = checkpoint.parent / RECORD_NAME
    if not record.is_file():
        return ""
    attempts = json.loads(record.read_text())["attempts"]
    kept = next(a for a in attempts if a["accepted"])
    text = f"start fit {kept['gate_value']:.3f} (seed {kept['seed']})"
    aside = [f"seed {a['seed']} at {a['gate_value']:.3f}" for a in attempts if not a["accepted"]]
    return text + (f"; set aside before it: {', '.join(aside)}" if aside else "")


def _name(checkpoint: str) -> str:
    """The checkpoint's run directory (``OUT/pretrain_seed1`` of ``OUT/pretrain_seed1/policy.pt``)."""
    return f"`{Path(checkpoint).parent}`"
