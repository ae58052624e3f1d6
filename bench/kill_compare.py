"""Two `pipeline run` output directories compared result by result (bench/kill_harness.py): each zarr store array
by array with its metadata, each checkpoint tensor by tensor, each JSON, YAML, Parquet, HDF5, npz, PNG, video and
TensorBoard result by value; the same files on both sides. What describes the machine and not the result is
left out: the stages' logs and invocation logs (INVOCATION_LOGS), values under keys naming a time, a wall clock,
a worker or a pid (VOLATILE_WORDS, a key ending in ``_s``), the report's cost section (times; its other numbers
are in report.json) and TensorBoard's file names and event wall times.

A store records digests of the files it was made from (``sources``: the demo files, ``checkpoint``: the policy),
whose bytes hold wall times (a demo's episode record, a checkpoint's meta): those digests differ between any two
runs, so each store is instead checked against the files of its own run (featurestore's ``verify`` with the
sources, the checkpoint's SHA-256), and compared across runs without them. The digests of the
attributes themselves (``integrity.attrs``) are checked the same way, within each run (``verify``), and left
out of the comparison: attributes hold the run's paths, and the attributes are compared relocated instead.

The runs may have been made at different output paths: the killed run's own path is replaced by the reference's
in every string and byte string it recorded (``relocated``) before the values are compared.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

IGNORED_DIRS = ("logs",)
#: Key words of values that are times, clocks or processes, not results (``wall_s``, ``seconds``, ``worker``,
#: ``env_steps_per_s``, ``started``, ...).
VOLATILE_WORDS = {"wall", "seconds", "started", "ended", "worker", "pid", "time", "date", "host", "hostname"}
#: Invocation logs inside result files, left out as the logs are: `pipeline demos` appends what each invocation
#: did (its attempts, steps, wall time: none after a resume that found the files complete) to the summary's
#: ``runs``; the per-task results (``tasks``) are compared.
INVOCATION_LOGS = {"demos_summary.json": ("runs",)}
COST_HEADING = "## Cost"
EVENTS_NAME = re.compile(r"^events\.out\.tfevents\.")
_MAX_SHOWN = 160


def volatile(key: str) -> bool:
    words = key.lower().split("_")
    return bool(VOLATILE_WORDS & set(words)) or "per_s" in key.lower() or words[-1] == "s"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= _MAX_SHOWN else text[:_MAX_SHOWN] + "..."


def same(got: Any, want: Any, where: str) -> Iterator[str]:
    """Differences between two decoded values (dicts without VOLATILE keys, tensors and arrays bit for bit)."""
    import torch

    if isinstance(want, torch.Tensor) or isinstance(got, torch.Tensor):
        if not (isinstance(got, torch.Tensor) and isinstance(want, torch.Tensor)):
            yield f"{where}: {type(got).__name__} vs {type(want).__name__}"
        elif got.dtype != want.dtype or got.shape != want.shape:
            yield f"{where}: {got.dtype}{tuple(got.shape)} vs {want.dtype}{tuple(want.shape)}"
        elif not torch.equal(got, want):
            yield f"{where}: tensor values differ (max |diff| {float((got.double() - want.double()).abs().max())})"
    elif isinstance(want, np.ndarray) or isinstance(got, np.ndarray):
        got, want = np.asarray(got), np.asarray(want)
        if got.dtype != want.dtype or got.shape != want.shape:
            yield f"{where}: {got.dtype}{got.shape} vs {want.dtype}{want.shape}"
        elif not np.array_equal(got, want, equal_nan=got.dtype.kind in "fc"):
            yield f"{where}: array values differ"
    elif isinstance(want, dict) and isinstance(got, dict):
        keys = [k for k in sorted(set(got) | set(want), key=str) if not volatile(str(k))]
        for key in keys:
            if key not in got or key not in want:
                yield f"{where}.{key}: only in {'the reference' if key in want else 'the killed run'}"
            else:
                yield from same(got[key], want[key], f"{where}.{key}")
    elif isinstance(want, list | tuple) and isinstance(got, list | tuple):
        if len(got) != len(want):
            yield f"{where}: {len(got)} items vs {len(want)}"
        for i, (g, w) in enumerate(zip(got, want, strict=False)):
            yield from same(g, w, f"{where}[{i}]")
    elif isinstance(want, str) and isinstance(got, str) and want[:1] in "{[" and _json(want) is not None:
        yield from same(_json(got), _json(want), where)  # JSON held in an attribute (HDF5)
    elif isinstance(want, float) and isinstance(got, float) and math.isnan(want) and math.isnan(got):
        return
    elif type(got) is not type(want) or got != want:
        yield f"{where}: {_short(got)} vs {_short(want)} (reference)"


def relocated(value: Any, old: str, new: str) -> Any:
    """``value`` with the path ``old`` replaced by ``new`` in every string, byte string and dictionary key."""
    if isinstance(value, str):
        return value.replace(old, new)
    if isinstance(value, bytes):
        return value.replace(old.encode(), new.encode())
    if isinstance(value, dict):
        return {relocated(k, old, new): relocated(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [relocated(v, old, new) for v in value]
    if isinstance(value, tuple):
        return tuple(relocated(v, old, new) for v in value)
    if isinstance(value, np.ndarray) and value.dtype.kind in "TO":  # zarr's string arrays (an index's paths)
        return np.array([relocated(v, old, new) for v in value.ravel()], dtype=value.dtype).reshape(
            value.shape
        )
    return value


def _json(text: str) -> Any:
    try:
        return json.loads(text)
    except (json.JSONDecodeError, TypeError):
        return None


def _zarr(path: Path) -> dict[str, Any]:
    """A store's files (a temporary one left behind shows), group attributes and every array's metadata and
    values, by path in the store."""
    import zarr

    found: dict[str, Any] = {
        "(files)": sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file())
    }

    def walk(group: zarr.Group, prefix: str) -> None:
        found[f"{prefix}(attributes)"] = _without_file_digests(dict(group.attrs))
        for name, member in group.members():
            if isinstance(member, zarr.Group):
                walk(member, f"{prefix}{name}/")
            else:
                found[f"{prefix}{name}"] = member[...]
                found[f"{prefix}{name}(metadata)"] = member.metadata.to_dict()

    walk(zarr.open_group(str(path), mode="r"), "")
    return found


def _without_file_digests(attrs: dict[str, Any]) -> dict[str, Any]:
    """A store's attributes with the digests of its files left out (the files they name are kept)."""
    kept = dict(attrs)
    if isinstance(kept.get("sources"), dict):
        kept["sources"] = sorted(kept["sources"])
    if isinstance(kept.get("checkpoint"), dict):
        kept["checkpoint"] = {k: v for k, v in kept["checkpoint"].items() if k != "sha256"}
    if isinstance(kept.get("integrity"), dict):  # digests of attributes that hold the run's paths
        kept["integrity"] = {k: v for k, v in kept["integrity"].items() if k != "attrs"}
    return kept


def store_problems(root: Path) -> list[str]:
    """What `pipeline store verify` finds in each store under ``root`` (the source files' digests included),
    and a recorded checkpoint digest that is not the checkpoint's."""
    from featurestore.persist import file_sha256
    from featurestore.store import FeatureStore
    from featurestore.verify import verify

    problems = []
    for path in sorted(p for p in root.rglob("*.zarr") if p.is_dir()):
        store = FeatureStore.open(path)
        problems += [f"{path.relative_to(root)}: {p}" for p in verify(store, check_sources=True)]
        checkpoint = store.attrs.get("checkpoint")
        if isinstance(checkpoint, dict) and file_sha256(checkpoint["path"]) != checkpoint["sha256"]:
            problems.append(
                f"{path.relative_to(root)}: checkpoint {checkpoint['path']} is not the one encoded"
            )
    return problems


def _hdf5(path: Path) -> dict[str, Any]:
    import h5py

    found: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        found["(attributes)"] = {k: _attr(v) for k, v in f.attrs.items()}

        def visit(name: str, obj: Any) -> None:
            found[f"{name}(attributes)"] = {k: _attr(v) for k, v in obj.attrs.items()}
            if isinstance(obj, h5py.Dataset):
                found[name] = obj[()]

        f.visititems(visit)
    return found


def _attr(value: Any) -> Any:
    return value.decode() if isinstance(value, bytes) else value


def _torch(path: Path) -> Any:
    import torch

    return torch.load(path, map_location="cpu", weights_only=False)


def _safetensors(path: Path) -> dict[str, Any]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return {"(metadata)": f.metadata(), **{k: f.get_tensor(k) for k in f.keys()}}  # noqa: SIM118


def _parquet(path: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    columns = [c for c in table.column_names if not volatile(c)]
    schema = table.schema
    return {
        "(schema)": [(f.name, str(f.type)) for f in schema],
        "(metadata)": {k.decode(): v.decode() for k, v in (schema.metadata or {}).items()},
        "rows": table.select(columns).to_pylist(),
    }


def _image(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image.convert("RGBA"))


def _video(path: Path) -> Any:
    import imageio.v3 as iio

    return iio.imread(path)


def _npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _yaml(path: Path) -> Any:
    import yaml

    return yaml.safe_load(path.read_text())


def _jsonl(path: Path) -> list[Any]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _markdown(path: Path) -> list[str]:
    """The lines of a markdown file without its cost section (times)."""
    kept, skipping = [], False
    for line in path.read_text().splitlines():
        if line.startswith("## "):
            skipping = line.startswith(COST_HEADING)
        if not skipping:
            kept.append(line)
    return kept


def _events(path: Path) -> list[tuple[str, int, float]]:
    """Every scalar of a TensorBoard events directory: (tag, step, value), without the wall times."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    scalars = []
    for file in sorted(p for p in path.iterdir() if EVENTS_NAME.match(p.name)):
        for event in EventFileLoader(str(file)).Load():
            for value in event.summary.value:
                number = value.simple_value if value.HasField("simple_value") else value.tensor.float_val[:]
                scalars.append((value.tag, event.step, number))
    return scalars


READERS: dict[str, Callable[[Path], Any]] = {
    ".json": lambda p: json.loads(p.read_text()),
    ".jsonl": _jsonl,
    ".yaml": _yaml,
    ".parquet": _parquet,
    ".pt": _torch,
    ".safetensors": _safetensors,
    ".hdf5": _hdf5,
    ".npz": _npz,
    ".png": _image,
    ".mp4": _video,
    ".md": _markdown,
}


def results(root: Path) -> dict[str, str]:
    """The results under ``root``: relative path -> kind (a suffix of READERS, ``zarr``, ``events``)."""
    found: dict[str, str] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if rel.parts[0] in IGNORED_DIRS or any(p.endswith(".zarr") for p in rel.parts[:-1]):
            continue
        if any(p == "tensorboard" for p in rel.parts[:-1]):
            continue
        if path.is_dir():
            if path.suffix == ".zarr":
                found[str(rel)] = "zarr"
            elif path.name == "tensorboard":
                found[str(rel)] = "events"
        else:
            found[str(rel)] = path.suffix or "(none)"
    return found


def compare_runs(got: Path, want: Path) -> tuple[list[str], dict[str, int]]:
    """(differences, count of results compared by kind) between the run at ``got`` and the reference."""
    got_files, want_files = results(got), results(want)
    differences = [f"{rel}: only in the reference" for rel in sorted(set(want_files) - set(got_files))]
    differences += [f"{rel}: only in the killed run" for rel in sorted(set(got_files) - set(want_files))]
    counts: dict[str, int] = {}
    for rel, kind in sorted(want_files.items()):
        if rel not in got_files:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        if kind == "zarr":
            reader: Callable[[Path], Any] = _zarr
        elif kind == "events":
            reader = _events
        elif kind in READERS:
            reader = READERS[kind]
        else:
            reader = Path.read_bytes
        left_out = INVOCATION_LOGS.get(Path(rel).name, ())
        pair = [relocated(reader(got / rel), str(got), str(want)), reader(want / rel)]
        pair = [{k: v for k, v in x.items() if k not in left_out} if left_out else x for x in pair]
        differences += list(same(*pair, rel))
    return differences + store_problems(got), counts
