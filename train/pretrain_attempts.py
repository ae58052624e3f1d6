"""Pretraining with a gate on the front's start fit: a front that mis-fits its own demonstrations' first steps
(``train.start_fit``) is set aside and trained again from another seed.

The same recipe sometimes draws a front whose mean NLL is as low as a good one's but which closes the fingers
and drives off at the episode's start, and then solves no base task in closed loop (docs/policy.md, "The spread
of the comparison recipe's fronts"). Such a draw is told apart without a simulator by its open-loop fit of the
first steps, so it is caught here, before any stage reads the front. Attempt ``k`` trains with seed
``seed + RESEED_STRIDE * k``; a rejected attempt's checkpoint moves to ``OUT/rejected/seed<S>/``, and
``OUT/start_fit.json`` records every attempt's fit and the decision. The last allowed attempt is kept whatever
its fit, with a warning. A killed command resumes: rejected attempts are found on disk, the running one resumes
from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from featurestore.persist import write_json_atomic
from featurestore.store import FeatureStore
from train.checkpoint import WEIGHTS_SUFFIX, load_checkpoint
from train.config import PolicyConfig
from train.pretrain import CHECKPOINT_NAME, PretrainResult, StepData, pretrain
from train.start_fit import GATE_PHASE, PhaseFit, gate_value, start_fit

log = logging.getLogger(__name__)

#: Seeds of successive attempts are this far apart, so that no attempt repeats another front's seed.
RESEED_STRIDE = 1000
REJECTED_DIR = "rejected"
RECORD_NAME = "start_fit.json"
#: What a rejected attempt leaves beside its checkpoint; the checkpoint itself moves last.
ATTEMPT_FILES = ("loss.png", Path(CHECKPOINT_NAME).with_suffix(".json").name)


def attempt_seed(config: PolicyConfig, attempt: int) -> int:
    return config.train.seed + RESEED_STRIDE * attempt


def rejected_checkpoint(out: Path, seed: int) -> Path:
    return out / REJECTED_DIR / f"seed{seed}" / CHECKPOINT_NAME


def pretrain_gated(
    config: PolicyConfig,
    store: FeatureStore,
    task_ids: list[int],
    out: Path,
    *,
    resume: bool,
    progress: bool,
    meta: dict[str, Any],
) -> PretrainResult:
    """``train.pretrain.pretrain`` until a front's start fit reaches ``config.train.start_fit_min`` (0: no
    gate), at most ``1 + config.train.reseeds`` attempts; returns the kept attempt's result."""
    gate = config.train.start_fit_min
    if gate <= 0:
        return pretrain(config, store, task_ids, out, resume=resume, progress=progress, meta=meta)

    data: StepData | None = None  # the store's steps, loaded once for every attempt and its fit

    def train(k: int) -> tuple[PretrainResult, list[PhaseFit]]:
        nonlocal data
        seeded = dataclasses.replace(
            config, train=dataclasses.replace(config.train, seed=attempt_seed(config, k))
        )
        attempt_meta = {**meta, "attempt": k, "requested_seed": config.train.seed}
        # a later attempt starts where the earlier one's checkpoint was moved away, or resumes its own
        result = pretrain(
            seeded,
            store,
            task_ids,
            out,
            resume=resume or k > 0,
            progress=progress,
            meta=attempt_meta,
            data=data,
        )
        data = result.data
        return result, start_fit(load_checkpoint(result.checkpoint)[0], data)

    attempts: list[dict[str, Any]] = []
    for k in range(config.train.reseeds):
        seed = attempt_seed(config, k)
        rejected = rejected_checkpoint(out, seed)
        if rejected.exists():  # set aside by an earlier start of this command
            if data is None:
                data = StepData(store, task_ids, config.window)
            fits = start_fit(load_checkpoint(rejected)[0], data)
            attempts.append(_record(seed, fits, accepted=False, checkpoint=rejected, out=out))
            continue
        result, fits = train(k)
        if gate_value(fits) >= gate:
            attempts.append(_record(seed, fits, accepted=True, checkpoint=result.checkpoint, out=out))
            _write_record(out, config, attempts)
            return result
        log.warning(
            "front of seed %d: start fit %.3f (%s) < %.3f: set aside in %s, training again from seed %d",
            seed,
            gate_value(fits),
            GATE_PHASE,
            gate,
            rejected.parent,
            attempt_seed(config, k + 1),
        )
        _set_aside(out, rejected)
        attempts.append(_record(seed, fits, accepted=False, checkpoint=rejected, out=out))
        _write_record(out, config, attempts)
    last = config.train.reseeds
    result, fits = train(last)
    if gate_value(fits) < gate:
        log.warning(
            "start fit %.3f < %.3f after %d attempts: keeping the last (seed %d)",
            gate_value(fits),
            gate,
            last + 1,
            attempt_seed(config, last),
        )
    attempts.append(
        _record(attempt_seed(config, last), fits, accepted=True, checkpoint=result.checkpoint, out=out)
    )
    _write_record(out, config, attempts)
    return result


def _set_aside(out: Path, rejected: Path) -> None:
    """Move the attempt's files to ``rejected``'s directory, the checkpoint (which marks it rejected) last."""
    rejected.parent.mkdir(parents=True, exist_ok=True)
    checkpoint = out / CHECKPOINT_NAME
    for name in (*ATTEMPT_FILES, checkpoint.with_suffix(WEIGHTS_SUFFIX).name):
        if (out / name).exists():
            (out / name).replace(rejected.parent / name)
    checkpoint.replace(rejected)


def _record(
    seed: int, fits: list[PhaseFit], *, accepted: bool, checkpoint: Path, out: Path
) -> dict[str, Any]:
    return {
        "seed": seed,
        "gate_value": gate_value(fits),
        "accepted": accepted,
        "checkpoint": str(checkpoint.relative_to(out)),
        "fits": [dataclasses.asdict(f) for f in fits],
    }


def _write_record(out: Path, config: PolicyConfig, attempts: list[dict[str, Any]]) -> None:
    write_json_atomic(
        out / RECORD_NAME,
        {
            "gate": {
                "phase": GATE_PHASE,
                "start_fit_min": config.train.start_fit_min,
                "reseeds": config.train.reseeds,
                "seed_stride": RESEED_STRIDE,
            },
            "attempts": attempts,
        },
    )
