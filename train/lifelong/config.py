"""Typed configuration of a lifelong run; saved into run.json and every stage checkpoint.

``LifelongSettings`` (``train.lifelong.settings``) holds what every algorithm shares. ``LifelongConfig`` is built
from it once the algorithms are discovered: one more field per settings subtree they declare (``config_type``,
``lifelong.<key>``: ``train.lifelong.algorithms.registry.config_subtrees``), so an algorithm's module brings its
own keys to ``--set``, ``--config`` files and the generated flags with no edit here. A subtree is recorded
(``featurestore.persist.to_dict``, compared on resume) in the runs of the algorithms that declare it only, unless
they declare it recorded in every run (``RECORDED_IF``). Algorithm modules read the config as ``stage.config`` and
do not import this module: it imports them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Any

from featurestore.persist import RECORDED_IF
from train.lifelong.algorithms import config_subtrees
from train.lifelong.algorithms.registry import ConfigSubtree
from train.lifelong.settings import LifelongSettings


def _subtree_field(subtree: ConfigSubtree) -> tuple[str, type, Any]:
    """``LifelongConfig``'s field of one algorithm settings subtree (recorded as the module docstring says)."""
    if subtree.key in {f.name for f in dataclasses.fields(LifelongSettings)}:
        raise TypeError(f"lifelong.{subtree.key}: an algorithm's settings key is a LifelongSettings field")
    metadata = {} if subtree.in_every_run else {RECORDED_IF: lambda c: c.algo in subtree.algorithms}
    return subtree.key, subtree.config_type, field(default_factory=subtree.config_type, metadata=metadata)


LifelongConfig = dataclasses.make_dataclass(
    "LifelongConfig",
    [_subtree_field(s) for s in config_subtrees()],
    bases=(LifelongSettings,),
    frozen=True,
    namespace={
        "__doc__": f"{LifelongSettings.__doc__}\n\nAnd each algorithm's settings under its key (module docstring)."
    },
)
LifelongConfig.__module__ = __name__  # where pickle finds it


# `paper`: batch 10, 100 epochs, AdamW 1e-4 with a linear schedule (paper Sec. 4 "Setup") and the paper's
# lifelong objective, one action per window for new and replayed samples alike (Sec. 3.1: the expectation over
# (o_<=t, a_t) ~ D_k u B of L_BC(pi(a_t | o_<=t), a_t)); the authors' release adds weight decay 0.1, 500 warm-up
# steps and gradient clipping at 100. `cpu`: a larger batch, 10 epochs at 3e-4 (the `cpu` pretraining's rate; 5
# epochs at 1e-4 left milk and orange juice at 0/10 through a front that can do them: docs/lifelong.md), the
# every-step loss on the new task's windows (up to 8 targets per window) and the `cpu` pretraining's held
# fingers (12 steps, weight 3).
LIFELONG_PRESETS: dict[str, LifelongConfig] = {
    "paper": LifelongConfig(epochs=100, batch_size=10, warmup_steps=500, loss_steps="last"),
    "cpu": LifelongConfig(epochs=10, lr=3e-4, gripper_hold_steps=12, gripper_hold_weight=3.0),
    "tiny": LifelongConfig(epochs=2, batch_size=8, warmup_steps=2),
}
