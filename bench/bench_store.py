"""Benchmark the feature store: encode throughput and bytes per step, against the authors' per-window way.

Measures, with one encoder (the front of ``--checkpoint``, or of ``--preset`` with its untrained head: the
cost is the same):
- frames/s of ``pipeline encode`` (each frame through the backbone once, batched) for several
  worker/thread settings, wall time including cluster start and model loading;
- frames/s when each training window of L steps is encoded separately at batch 1 (the authors' release
  writes one file per window, so every frame is encoded L times);
- bytes per step of this store (stored, compressed), of per-window float32 ``.pt`` files, and of raw image
  replay (the demo HDF5 bytes per step), plus a P=0.5 replay buffer's referenced bytes.

    nice -n 10 .venv/bin/python bench/bench_store.py [--data data/demos] --suite libero_object --tasks 0,1 \
        --out bench/results/store.md
"""

from __future__ import annotations

import argparse
import io
import logging
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from featurestore.replay import ReplayBuffer, ReplayConfig  # noqa: E402
from featurestore.store import FeatureStore  # noqa: E402
from pipeline.encode import EncodeConfig, run_encode  # noqa: E402
from pipeline.encoders import EncoderSpec, LatentEncoder, read_episode  # noqa: E402
from pipeline.source_tasks import resolve_tasks  # noqa: E402
from train.config import PROPRIO_PARTS  # noqa: E402


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="demo dir; default: render random-walk episodes (see --render)")
    p.add_argument("--render", default="3x80", help="without --data: EPISODESxSTEPS per task to render")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="0,1")
    p.add_argument("--checkpoint")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--settings", default="0x1,1x1,2x1,1x2", help="workers x torch-threads runs of encode")
    p.add_argument("--windows", type=int, default=40, help="windows encoded one by one (authors' way)")
    p.add_argument("--out", default="bench/results/store.md")
    return p.parse_args()


def render_demos(out: Path, suite: str, tasks: list[int], episodes: int, steps: int) -> None:
    """Real LIBERO frames for the bench: seeded random-walk episodes (not demonstrations of success)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from pipeline.demos import DemoFileWriter, Episode
    from pipeline.demos.schema import demo_file_name
    from sim.envs import make_env

    for task in tasks:
        env = make_env(suite, task)
        header = {"problem_info": env.problem_info, "bddl_file_name": str(env.task.bddl_file), "env_args": {}}
        writer = DemoFileWriter(out / suite / demo_file_name(env.task.name), header)
        rng = np.random.default_rng(task)
        for ep in range(episodes):
            obs = env.reset(ep)
            record: dict[str, list] = {k: [] for k in obs}
            actions, states, robot = [], [], []
            for _ in range(steps):
                for k, v in obs.items():
                    record[k].append(v)
                states.append(env.sim_state())
                robot.append(env.robot_state())
                actions.append(np.concatenate([rng.uniform(-0.3, 0.3, 6), [-1.0]]))
                obs, _ = env.step(actions[-1])
            arrays = {k: np.stack(v) for k, v in record.items()}
            writer.append(
                Episode(arrays, np.stack(actions), np.stack(states), np.stack(robot), env.model_xml())
            )
        writer.finish()
        env.close()


def checkpoint_for(args: argparse.Namespace, tmp: Path) -> str:
    if args.checkpoint:
        return args.checkpoint
    from train.checkpoint import save_checkpoint
    from train.config import preset
    from train.policy import Policy

    torch.manual_seed(0)
    config = preset(args.preset)
    path = tmp / f"{args.preset}.pt"
    save_checkpoint(path, Policy(config), config, {"note": "bench: untrained head"})
    return str(path)


class SteadyRate(logging.Handler):
    """Picks the steady-state frames/s that ``run_encode`` logs (time after its first episode)."""

    def __init__(self) -> None:
        super().__init__()
        self.rate = float("nan")

    def emit(self, record: logging.LogRecord) -> None:
        if record.getMessage().startswith("steady state:"):
            self.rate = float(record.args[-1])


def encode_runs(args, checkpoint: str, tasks, tmp: Path) -> tuple[list[dict], Path]:
    rows, store_path = [], None
    for setting in args.settings.split(","):
        workers, threads = (int(x) for x in setting.split("x"))
        path = tmp / f"store_{workers}x{threads}.zarr"
        spec = EncoderSpec("latents", checkpoint, batch=32, torch_threads=threads)
        config = EncodeConfig(
            spec, args.data, str(path), args.suite, tuple(args.tasks.split(",")), workers=workers
        )
        torch.set_num_threads(threads)
        steady = SteadyRate()
        logging.getLogger("pipeline.encode").addHandler(steady)
        start = time.perf_counter()
        store = run_encode(config, tasks)
        wall = time.perf_counter() - start
        logging.getLogger("pipeline.encode").removeHandler(steady)
        frames = 2 * store.n_steps
        rows.append(
            {
                "workers": workers,
                "threads": threads,
                "steps": store.n_steps,
                "wall_s": wall,
                "frames_per_s": frames / wall,
                "steady_frames_per_s": steady.rate,
            }
        )
        logging.info("encode %sx%s: %.1f s, %.1f frames/s", workers, threads, wall, frames / wall)
        store_path = store_path or path
    return rows, store_path


def per_window(encoder: LatentEncoder, store: FeatureStore, n_windows: int, window: int) -> dict:
    """Encode ``n_windows`` windows of ``window`` steps separately, one frame at a time (batch 1)."""
    rng = np.random.default_rng(0)
    steps = np.sort(rng.choice(store.steps_of(), size=n_windows, replace=False))
    index = store.window_index(steps, window)
    eps = store.episodes()
    episode_ids = store.episode_of(steps)
    cache: dict[int, tuple] = {}
    lang = torch.from_numpy(encoder.language([store.tasks[0].instruction])[0][0])[None]
    torch.set_num_threads(1)
    elapsed = 0.0
    for row, ep in zip(index, episode_ids, strict=True):
        if ep not in cache:
            i = int(np.flatnonzero(eps.id == ep)[0])
            cache = {ep: (read_episode(str(eps.source_file[i]), str(eps.demo_key[i])), int(eps.start[i]))}
        (obs, _), start = cache[ep]
        t0 = time.perf_counter()
        with torch.no_grad():
            for g in row:
                j = int(g) - start
                av = encoder.front.backbone_features(
                    torch.from_numpy(np.ascontiguousarray(obs["agentview_rgb"][j : j + 1]))
                )
                eih = encoder.front.backbone_features(
                    torch.from_numpy(np.ascontiguousarray(obs["eye_in_hand_rgb"][j : j + 1]))
                )
                proprio = torch.from_numpy(
                    np.concatenate([obs[k][j : j + 1] for k in PROPRIO_PARTS], 1)
                ).float()
                encoder.front.tokens(av, eih, proprio, lang)
        elapsed += time.perf_counter() - t0
    return {
        "windows": n_windows,
        "s_per_window": elapsed / n_windows,
        "frames_per_s": 2 * window * n_windows / elapsed,
        "dataset_steps_per_s": n_windows / elapsed,
    }


def sizes(store: FeatureStore, window: int) -> dict:
    m, e = store.specs["latents"].shape_tail
    buf = io.BytesIO()
    torch.save({"obs": torch.zeros(window, m, e), "actions": torch.zeros(7)}, buf)
    stored = store.stored_bytes()
    demo_bytes = sum(Path(p).stat().st_size for p in store.sources)
    replay = ReplayBuffer(ReplayConfig(p=0.5), store.fingerprint)
    for t in range(len(store.tasks)):
        replay.add_task(store, t)
    rb = replay.nbytes(store, window)
    return {
        "store_stored": sum(stored.values()) / store.n_steps,
        "store_raw": store.row_bytes(),
        "per_window_pt": len(buf.getvalue()),
        "per_window_raw": window * m * e * 4 + 7 * 4,
        "raw_images": 2 * 128 * 128 * 3,
        "demo_hdf5": demo_bytes / store.n_steps,
        "replay_bytes": rb["bytes"],
        "replay_steps": rb["steps"],
        "steps": store.n_steps,
    }


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    args = parse()
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench_store_") as tmp_name:
        tmp = Path(tmp_name)
        checkpoint = checkpoint_for(args, tmp)
        if not args.data:
            episodes, steps = (int(x) for x in args.render.split("x"))
            args.data = str(tmp / "demos")
            render_demos(
                Path(args.data), args.suite, [int(t) for t in args.tasks.split(",")], episodes, steps
            )
            data_note = f"rendered random-walk episodes ({args.render} per task, real LIBERO frames)"
        else:
            data_note = args.data
        tasks = resolve_tasks(args.data, args.suite, tuple(args.tasks.split(",")))
        runs, store_path = encode_runs(args, checkpoint, tasks, tmp)
        store = FeatureStore.open(store_path)
        encoder = LatentEncoder(EncoderSpec("latents", checkpoint))
        window = int(store.attrs["window"])
        pw = per_window(encoder, store, args.windows, window)
        sz = sizes(store, window)
        lines = [
            "# Feature store benchmark",
            "",
            f"Command: `nice -n 10 .venv/bin/python {' '.join(shlex.quote(a) for a in sys.argv)}`",
            "",
            f"Machine: {os.cpu_count()} cores shared with other jobs (load average {load:.1f} at start). Data: "
            f"{data_note}, {args.suite} tasks {args.tasks}, {store.n_steps} steps ({2 * store.n_steps} frames), "
            f"encoder: front of {'--checkpoint' if args.checkpoint else f'preset {args.preset} (untrained head)'}, "
            f"E={store.attrs['E']}, M={store.attrs['M']}, window L={window}.",
            "",
            "## Encode throughput",
            "",
            "| how | workers | torch threads | wall s | frames/s (wall) | frames/s (after 1st episode) |",
            "|---|---|---|---|---|---|",
        ]
        for r in runs:
            how = "pipeline encode (inline)" if r["workers"] == 0 else "pipeline encode (dask LocalCluster)"
            lines.append(
                f"| {how} | {r['workers']} | {r['threads']} | {r['wall_s']:.1f} | {r['frames_per_s']:.1f} | "
                f"{r['steady_frames_per_s']:.1f} |"
            )
        best = max(r["steady_frames_per_s"] for r in runs)
        lines += [
            f"| per window, batch 1 ({pw['windows']} windows) | 0 | 1 | {pw['s_per_window'] * pw['windows']:.1f} | "
            f"{pw['frames_per_s']:.1f} | {pw['frames_per_s']:.1f} |",
            "",
            f"Per-window encoding covers {pw['dataset_steps_per_s']:.2f} dataset steps/s (each window re-encodes "
            f"{window} steps x 2 cameras); the store covers {best / 2:.1f} steps/s: "
            f"{best / 2 / pw['dataset_steps_per_s']:.1f}x faster for one pass over the data. Wall times include "
            "cluster start and model loading in every worker; the last column excludes them (time from the first "
            "committed episode to the last).",
            "",
            "## Bytes per step",
            "",
            "| storage | bytes/step |",
            "|---|---|",
            f"| this store, stored (latents f16 + actions f32, blosc-zstd) | {sz['store_stored']:.0f} |",
            f"| this store, uncompressed | {sz['store_raw']} |",
            f"| per-window float32 `.pt` file (torch.save of [L, M, E] + action) | {sz['per_window_pt']} |",
            f"| per-window float32, raw tensor bytes | {sz['per_window_raw']} |",
            f"| raw image replay, two 128x128x3 uint8 frames | {sz['raw_images']} |",
            f"| raw demo HDF5 files (all keys), measured | {sz['demo_hdf5']:.0f} |",
            "",
            f"Replay buffer at P=0.5 over these tasks: {sz['replay_steps']} of {sz['steps']} steps, "
            f"{sz['replay_bytes'] / 2**20:.2f} MiB referenced (latents over the union of the kept windows + "
            "actions, uncompressed).",
            "",
        ]
        write_lines_atomic(args.out, lines)
        print("\n".join(lines))


if __name__ == "__main__":
    main()
