"""Prints SequenceReplay insert rate, batch sampling time and (optionally) checkpoint cost.

    python benchmarks/replay.py [--capacity 20000] [--batch-size 256] [--seq-len 11] [--json]
                                [--checkpoint-dir DIR]   # also time Checkpointer save/restore
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from jax_interp_drive.checkpoint import Checkpointer
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.replay import SequenceReplay


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--capacity", type=int, default=20_000, help="steps stored (paper: 100000)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seq-len", type=int, default=11)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=30, help="timed sample calls")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.add_argument("--checkpoint-dir", help="time saving/restoring the full replay under this folder")
    args = parser.parse_args()

    shape = (args.image_size, args.image_size, 3)
    replay = SequenceReplay(args.capacity, args.seq_len, {name: shape for name in SENSOR_NAMES}, 2, args.seed)
    rng = np.random.default_rng(args.seed)
    image_pool = rng.integers(0, 256, (64, *shape), dtype=np.uint8)  # (64, S, S, 3) reused images
    episode_length = 500

    start = time.perf_counter()
    for t in range(args.capacity):
        is_first = t % episode_length == 0
        replay.add(
            {
                **{name: image_pool[(t + k) % 64] for k, name in enumerate(SENSOR_NAMES)},
                "action": np.zeros(2, np.float32) if is_first else rng.uniform(-1, 1, 2).astype(np.float32),
                "reward": np.float32(0.0 if is_first else 1.0),
                "is_first": is_first,
                "is_terminal": False,
                "is_truncated": t % episode_length == episode_length - 1,
            }
        )
    insert_seconds = time.perf_counter() - start

    batch = replay.sample(args.batch_size)  # warm-up
    fresh_ms, reused_ms = [], []
    for _ in range(args.repeats):
        start = time.perf_counter()
        replay.sample(args.batch_size)
        fresh_ms.append(1e3 * (time.perf_counter() - start))
        start = time.perf_counter()
        replay.sample(args.batch_size, out=batch)
        reused_ms.append(1e3 * (time.perf_counter() - start))
    batch_mb = sum(array.nbytes for array in batch.values()) / 2**20

    figures = {
        "capacity": args.capacity,
        "replay_gib_at_capacity": replay.nbytes / 2**30,
        "insert_steps_per_s": args.capacity / insert_seconds,
        "batch": f"{args.batch_size}x{args.seq_len}x{len(SENSOR_NAMES)}x{args.image_size}x{args.image_size}x3",
        "batch_mib": batch_mb,
        "sample_ms_median": float(np.median(fresh_ms)),
        "sample_ms_p90": float(np.percentile(fresh_ms, 90)),
        "sample_into_out_ms_median": float(np.median(reused_ms)),
    }
    if args.checkpoint_dir:
        figures.update(checkpoint_figures(replay, Path(args.checkpoint_dir)))
    if args.json:
        print(json.dumps(figures))
    else:
        for key, value in figures.items():
            print(f"{key:>26}: {value:.2f}" if isinstance(value, float) else f"{key:>26}: {value}")


def checkpoint_figures(replay: SequenceReplay, parent: Path) -> dict[str, float]:
    """Seconds to save and restore the replay's state through a Checkpointer (then deleted)."""
    parent.mkdir(parents=True, exist_ok=True)
    directory = Path(tempfile.mkdtemp(prefix="replay_ckpt_", dir=parent))
    try:
        agent_stub = {"unused": np.zeros(1, np.float32)}
        with Checkpointer(directory) as checkpointer:
            start = time.perf_counter()
            checkpointer.save(1, agent_stub, {"replay": replay.state_dict()})
            save_seconds = time.perf_counter() - start
            start = time.perf_counter()
            _, _, host_state = checkpointer.restore(agent_stub)
            restore_seconds = time.perf_counter() - start
        start = time.perf_counter()
        replay.load_state_dict(host_state["replay"])
        load_seconds = time.perf_counter() - start
        disk_gib = sum(path.stat().st_size for path in directory.rglob("*") if path.is_file()) / 2**30
    finally:
        shutil.rmtree(directory)
    return {"checkpoint_save_s": save_seconds, "checkpoint_restore_s": restore_seconds,
            "replay_load_state_s": load_seconds, "checkpoint_disk_gib": disk_gib}


if __name__ == "__main__":
    main()
