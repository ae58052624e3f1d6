"""Write LIBERO-format demo files incrementally, resumably, and never half-written under the final name.

Episodes are appended to ``.<name>.partial`` beside the final file (flushed after each demo); ``finish()``
writes the totals and renames it onto ``<task>_demo.hdf5``. Re-opening a partial file keeps its complete demos
(a demo's ``num_samples`` attribute is written last, so a demo cut off mid-write is recognised and dropped).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from featurestore.errors import InputError
from pipeline.demos import schema

log = logging.getLogger(__name__)

IMAGE_COMPRESSION = {"compression": "gzip", "compression_opts": 4}
GENERATION_ATTR = "mlr_ifa_generation"
EPISODE_ATTR = "mlr_ifa_episode"


@dataclass
class Episode:
    """One recorded demonstration: per-step arrays of equal length T (observation before each action)."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray
    states: np.ndarray
    robot_states: np.ndarray
    model_file: str
    # What was executed where it differs from ``actions`` (pushed demonstrations); None: the same.
    executed_actions: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


def partial_path(final: Path) -> Path:
    return final.parent / f".{final.name}.partial"


#: Generation settings that change what a demo holds: a partial file made with others is not resumed.
DATA_SETTINGS = ("render_lod", "env", "push")


def _data_settings(raw: Any) -> dict[str, Any]:
    generation = json.loads(raw) if isinstance(raw, str | bytes) else dict(raw or {})
    config = generation.get("config", {})
    return {"render_lod": generation.get("render_lod"), "env": config.get("env"), "push": config.get("push")}


def _check_resumable(partial: Path, recorded: Any, wanted: Any) -> None:
    """Refuse to append demos made one way to a partial file whose demos were made another way."""
    if recorded is None or wanted is None:
        return
    old, new = _data_settings(recorded), _data_settings(wanted)
    differ = [k for k in DATA_SETTINGS if old[k] != new[k]]
    if differ:
        raise InputError(
            f"{partial}: its demos were generated with other {', '.join(differ)} settings "
            f"({', '.join(f'{k}={old[k]!r}' for k in differ)}; now {', '.join(f'{k}={new[k]!r}' for k in differ)}): "
            "delete it, or generate into another --out"
        )


class DemoFileWriter:
    """Appends episodes to a demo file of one task; ``finish()`` publishes it."""

    def __init__(self, final: str | os.PathLike, header: dict[str, Any]) -> None:
        self.final = Path(final)
        self.partial = partial_path(self.final)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self._file = self._open_partial()
        data = self._file.require_group("data")
        if len(data):
            try:
                _check_resumable(self.partial, data.attrs.get(GENERATION_ATTR), header.get(GENERATION_ATTR))
            except InputError:
                self._file.close()
                raise
        for name, value in header.items():
            data.attrs[name] = value if not isinstance(value, dict) else json.dumps(value)
        self._data = data

    def _open_partial(self) -> h5py.File:
        if self.partial.exists():
            try:
                f = h5py.File(self.partial, "a")
            except OSError as err:
                log.warning("discarding unreadable partial file %s (%s)", self.partial, err)
                self.partial.unlink()
            else:
                data = f.require_group("data")
                for key in [k for k in data if "num_samples" not in data[k].attrs]:
                    log.warning("%s: dropping incomplete %s", self.partial, key)
                    del data[key]
                if len(data):
                    log.info("resuming %s with %d complete demos", self.partial, len(data))
                return f
        return h5py.File(self.partial, "w")

    @property
    def num_demos(self) -> int:
        return sum(1 for k in self._data if k.startswith("demo_"))

    def episode_meta(self) -> list[dict[str, Any]]:
        """The ``meta`` of every demo already written (for resuming attempt bookkeeping)."""
        out = []
        for key in sorted(self._data, key=schema.demo_index):
            raw = self._data[key].attrs.get(EPISODE_ATTR)
            out.append(json.loads(raw) if raw is not None else {})
        return out

    def append(self, ep: Episode) -> str:
        """Write ``ep`` as the next ``demo_<i>``; return its key."""
        t = len(ep)
        key = f"demo_{self.num_demos}"
        g = self._data.create_group(key)
        obs = g.create_group("obs")
        for name, arr in ep.obs.items():
            arr = np.asarray(arr)
            if arr.dtype == np.uint8 and arr.ndim == 4:
                obs.create_dataset(name, data=arr, chunks=(min(t, 32), *arr.shape[1:]), **IMAGE_COMPRESSION)
            else:
                obs.create_dataset(name, data=arr.astype(np.float64))
        g.create_dataset("actions", data=np.asarray(ep.actions, dtype=np.float64))
        if ep.executed_actions is not None:
            g.create_dataset("executed_actions", data=np.asarray(ep.executed_actions, dtype=np.float64))
        g.create_dataset("states", data=np.asarray(ep.states, dtype=np.float64))
        g.create_dataset("robot_states", data=np.asarray(ep.robot_states, dtype=np.float64))
        marks = np.zeros(t, dtype=np.uint8)
        marks[-1] = 1
        g.create_dataset("rewards", data=marks)
        g.create_dataset("dones", data=marks.copy())
        g.attrs["model_file"] = ep.model_file
        g.attrs["init_state"] = np.asarray(ep.states[0], dtype=np.float64)
        g.attrs[EPISODE_ATTR] = json.dumps(ep.meta, sort_keys=True)
        g.attrs["num_samples"] = t  # written last: marks the demo complete
        self._file.flush()
        return key

    def finish(self) -> Path:
        """Write ``num_demos`` and ``total``, close, and rename onto the final name."""
        keys = [k for k in self._data if k.startswith("demo_")]
        self._data.attrs["num_demos"] = len(keys)
        self._data.attrs["total"] = int(sum(int(self._data[k].attrs["num_samples"]) for k in keys))
        self._file.close()
        os.replace(self.partial, self.final)
        return self.final

    def close(self) -> None:
        """Close without publishing (the partial file stays for a later resume)."""
        if self._file.id.valid:
            self._file.close()
