"""Read and validate LIBERO demonstration files (official or generated: same layout, see ``schema``).

Float datasets are checked for NaN/inf when read (``DemoFile.demo``, ``DemoFile.check_finite``): a non-finite
value is a ``DemoFormatError`` naming the file, demo and key, so it never reaches a store or a loss.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from featurestore.errors import InputError
from pipeline.demos import schema

log = logging.getLogger(__name__)


class DemoFormatError(InputError):
    """A demonstration file does not follow LIBERO's layout; the message names file, demo and key."""


@dataclass
class Demo:
    """One demonstration, fully in memory. ``obs`` maps LIBERO's observation keys to (T, ...) arrays."""

    key: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    states: np.ndarray | None = None
    robot_states: np.ndarray | None = None
    rewards: np.ndarray | None = None
    dones: np.ndarray | None = None
    init_state: np.ndarray | None = None
    model_file: str | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])


@dataclass(frozen=True)
class DemoFile:
    """A validated demo file's metadata; ``demo(key)`` reads one demo (the file is opened per call)."""

    path: Path
    task_name: str
    instruction: str
    problem_info: dict[str, Any]
    bddl_file: str | None
    env_args: dict[str, Any] | None
    demo_keys: tuple[str, ...]
    lengths: dict[str, int]
    attrs: dict[str, Any]

    @property
    def num_demos(self) -> int:
        return len(self.demo_keys)

    @property
    def render_lod(self) -> str:
        """The ``lod_identity`` of the frames: generated files record it, files generated before it was
        recorded hold the level's name (revision 1 of a non-full level), anything else (LIBERO's official
        files) was rendered at ``full``."""
        from pipeline.demos.writer import GENERATION_ATTR
        from sim.render_lod import recorded_identity

        raw = self.attrs.get(GENERATION_ATTR)
        if raw is None:
            return "full"
        try:
            generation = json.loads(raw)
            if "render_lod" in generation:
                return str(generation["render_lod"])
            lod = str(generation["config"]["env"]["render"].get("lod", "full"))
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
            raise DemoFormatError(
                f"{self.path}: data attribute {GENERATION_ATTR!r} is malformed ({err})"
            ) from None
        return recorded_identity(lod)

    @property
    def total(self) -> int:
        return sum(self.lengths.values())

    def demo(self, key: str, obs_keys: Sequence[str] | None = None) -> Demo:
        """Read demo ``key``; ``obs_keys`` limits which observation arrays are loaded (default all)."""
        if key not in self.lengths:
            raise DemoFormatError(f"{self.path}: no demo {key!r} (have {', '.join(self.demo_keys)})")
        with _open(self.path) as f:
            g = f["data"][key]
            names = list(g["obs"].keys()) if obs_keys is None else list(obs_keys)
            missing = [k for k in names if k not in g["obs"]]
            if missing:
                raise DemoFormatError(f"{self.path}: {key}: missing obs key(s) {missing}")
            optional = {
                k: g[k][()] if k in g else None for k in ("states", "robot_states", "rewards", "dones")
            }
            init = g.attrs.get("init_state")
            model = g.attrs.get("model_file")
            obs = {k: g["obs"][k][()] for k in names}
            actions = g["actions"][()]
            for name, values in {
                "actions": actions,
                **{f"obs/{k}": v for k, v in obs.items()},
                **optional,
            }.items():
                if values is not None:
                    check_finite(self.path, key, name, values)
            return Demo(
                key=key,
                obs=obs,
                actions=actions,
                init_state=None if init is None else np.asarray(init, dtype=np.float64),
                model_file=None if model is None else _as_str(model),
                attrs={
                    k: _attr_value(v) for k, v in g.attrs.items() if k not in ("model_file", "init_state")
                },
                **optional,
            )

    def check_finite(self, keys: Sequence[str], datasets: Sequence[str]) -> None:
        """Read ``datasets`` (e.g. ``actions``, ``obs/joint_states``) of demos ``keys`` and raise
        ``DemoFormatError`` naming file, demo and key at the first NaN or inf (only these datasets are read)."""
        with _open(self.path) as f:
            for key in keys:
                if key not in self.lengths:
                    raise DemoFormatError(f"{self.path}: no demo {key!r} (have {', '.join(self.demo_keys)})")
                g = f["data"][key]
                for name in datasets:
                    if name in g:
                        check_finite(self.path, key, name, g[name][()])

    def demos(self, obs_keys: Sequence[str] | None = None) -> Iterator[Demo]:
        for key in self.demo_keys:
            yield self.demo(key, obs_keys)


def check_finite(
    path: str | Path, key: str, name: str, values: np.ndarray, steps: np.ndarray | None = None
) -> None:
    """``DemoFormatError`` if float dataset ``name`` of demo ``key`` holds NaN or inf; ``values`` are rows
    ``steps`` of the dataset (default: all of it, from step 0)."""
    values = np.asarray(values)
    if values.dtype.kind != "f" or values.ndim == 0:
        return
    finite = np.isfinite(values)
    if finite.all():
        return
    where = np.argwhere(~finite)[0]
    value = values[tuple(where)]
    step = int(where[0] if steps is None else np.asarray(steps)[where[0]])
    bad = int((~finite.reshape(len(values), -1)).any(axis=1).sum())
    raise DemoFormatError(
        f"{path}: {key}: dataset {name!r} holds non-finite values ({value} at step {step}"
        + (f", column {where[1]}" if len(where) > 1 else "")
        + f"; {bad} of {len(values)} {'steps' if steps is None else 'steps read'}); fix or regenerate the file"
    )


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except (OSError, ValueError) as err:
        raise DemoFormatError(f"{path}: not a readable HDF5 file ({err})") from err


def _as_str(v: Any) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _attr_value(v: Any) -> Any:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _json_attr(path: Path, attrs: Any, name: str) -> dict[str, Any] | None:
    if name not in attrs:
        return None
    try:
        value = json.loads(_as_str(attrs[name]))
    except json.JSONDecodeError as err:
        raise DemoFormatError(f"{path}: data attribute {name!r} is not valid JSON ({err})") from err
    if not isinstance(value, dict):
        raise DemoFormatError(f"{path}: data attribute {name!r} must be a JSON object")
    return value


def _check_demo(path: Path, key: str, g: h5py.Group) -> int:
    length: int | None = None
    for spec in schema.FIELDS:
        if spec.path not in g:
            if spec.required:
                raise DemoFormatError(f"{path}: {key}: missing dataset {spec.path!r}")
            continue
        ds = g[spec.path]
        if not isinstance(ds, h5py.Dataset):
            raise DemoFormatError(f"{path}: {key}: {spec.path!r} is not a dataset")
        shape = ds.shape
        ok = len(shape) == 1 + len(spec.trailing) and all(
            want is None or want == got for want, got in zip(spec.trailing, shape[1:], strict=False)
        )
        if not ok:
            want = "(T, " + ", ".join("*" if w is None else str(w) for w in spec.trailing) + ")"
            raise DemoFormatError(f"{path}: {key}: {spec.path!r} has shape {shape}, expected {want}")
        if not _dtype_ok(spec, ds.dtype):
            want = (
                "uint8"
                if spec.path.startswith("obs/") and spec.kind == "u"
                else {"f": "float", "u": "integer"}[spec.kind]
            )
            raise DemoFormatError(f"{path}: {key}: {spec.path!r} has dtype {ds.dtype}, expected {want}")
        if length is None:
            length = shape[0]
            if length == 0:
                raise DemoFormatError(f"{path}: {key}: empty demo ({spec.path!r} has 0 steps)")
        elif shape[0] != length:
            raise DemoFormatError(
                f"{path}: {key}: mismatched lengths: {spec.path!r} has {shape[0]} steps, actions have {length}"
            )
    assert length is not None
    declared = g.attrs.get("num_samples")
    if declared is not None and int(declared) != length:
        raise DemoFormatError(
            f"{path}: {key}: attribute num_samples={int(declared)} but datasets have {length} steps"
        )
    return length


def _dtype_ok(spec: schema.Field, dtype: np.dtype) -> bool:
    if spec.kind == "f":
        return dtype.kind == "f"
    if spec.path.startswith("obs/"):
        return dtype == np.uint8  # images
    return dtype.kind in "uib"


def open_hdf5_demo_file(path: str | Path) -> DemoFile:
    """Open and validate a LIBERO HDF5 demo file (every demo's keys, shapes, dtypes, lengths; no data is read).
    ``pipeline.demos.sources.open_demo_file`` opens any demo source, LeRobot task sources too."""
    path = Path(path)
    if not path.is_file():
        raise DemoFormatError(f"{path}: no such file")
    with _open(path) as f:
        if "data" not in f or not isinstance(f["data"], h5py.Group):
            raise DemoFormatError(f"{path}: missing group 'data'")
        data = f["data"]
        for name in schema.DATA_ATTRS_REQUIRED:
            if name not in data.attrs:
                raise DemoFormatError(f"{path}: data: missing attribute {name!r}")
        problem_info = _json_attr(path, data.attrs, "problem_info") or {}
        if "language_instruction" not in problem_info:
            raise DemoFormatError(f"{path}: data attribute 'problem_info' lacks 'language_instruction'")
        keys = sorted((k for k in data if k.startswith("demo_")), key=_demo_sort_key(path))
        if not keys:
            raise DemoFormatError(f"{path}: data holds no demo_<i> groups")
        lengths = {k: _check_demo(path, k, data[k]) for k in keys}
        declared = data.attrs.get("num_demos")
        if declared is not None and int(declared) != len(keys):
            raise DemoFormatError(
                f"{path}: data attribute num_demos={int(declared)} but {len(keys)} demos found"
            )
        bddl = data.attrs.get("bddl_file_name")
        return DemoFile(
            path=path,
            task_name=schema.task_name_of(path.name),
            instruction=str(problem_info["language_instruction"]).strip(),
            problem_info=problem_info,
            bddl_file=None if bddl is None else _as_str(bddl),
            env_args=_json_attr(path, data.attrs, "env_args"),
            demo_keys=tuple(keys),
            lengths=lengths,
            attrs={k: _attr_value(v) for k, v in data.attrs.items()},
        )


def _demo_sort_key(path: Path) -> Any:
    def key(k: str) -> int:
        try:
            return schema.demo_index(k)
        except ValueError as err:
            raise DemoFormatError(f"{path}: bad demo group name {k!r} (expected demo_<int>)") from err

    return key


def find_hdf5_demo_files(data_dir: str | Path, suite: str) -> dict[str, Path]:
    """``{task_name: path}`` for ``data_dir/<suite>/*_demo.hdf5``, in the suite's task order when known
    (files of tasks not in the suite follow, sorted by name)."""
    folder = Path(data_dir) / suite
    if not folder.is_dir():
        raise InputError(f"no demo folder {folder} (expected {data_dir}/<suite>/<task>_demo.hdf5)")
    found = {schema.task_name_of(p.name): p for p in sorted(folder.glob(f"*{schema.DEMO_FILE_SUFFIX}"))}
    if not found:
        raise InputError(f"{folder}: no *{schema.DEMO_FILE_SUFFIX} files")
    try:
        from sim.envs import suite_tasks

        order = [t.name for t in suite_tasks(suite)]
    except InputError:
        order = []
    ranked = [n for n in order if n in found] + sorted(n for n in found if n not in order)
    return {n: found[n] for n in ranked}
