"""Lifelong algorithms, one module each, discovered: importing this package imports every module in its folder,
and each registers its classes with ``@register`` (``registry``), so a new module is a new ``--algo`` choice.

The interface (hooks, ``Stage``, ``StagePlan``, ``Batch``) is ``base``; docs/lifelong.md describes it. The paper's
Table 1 baselines ``sequential`` and ``er`` (LIBERO's / LOTUS's) train every part that pretraining trains, the
front head included; this project's frozen-front algorithms (``mlr``, ``mlr_ifa``, ``multitask`` and the
ablations ``sequential_frozen``, ``er_frozen``) train only the decoder and GMM head, on store latents.
"""

from __future__ import annotations

import importlib
import pkgutil

from train.lifelong.algorithms.registry import (
    ALGORITHMS,
    algorithm_names,
    config_subtrees,
    get_algorithm,
    loss_label,
    register,
    table_order,
)

__all__ = [
    "ALGORITHMS",
    "algorithm_names",
    "config_subtrees",
    "get_algorithm",
    "loss_label",
    "register",
    "table_order",
]

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")
