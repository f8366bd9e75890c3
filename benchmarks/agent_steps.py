"""Seconds per train step of every agent at an experiment config (default: the CPU preset).

Each agent (latent SAC, DQN, DDPG, TD3, SAC-LSTM and the privileged-state SAC) is built from its
group of the config, with the observations its policy reads turned on as in training
(``experiment.add_policy_observations``), and stepped on a random replay batch of its own
shape (``batch_size`` windows of ``seq_len`` steps). The step timed is the agent's public
``train_step``, host-side checks included: what the training loop pays per update. FLOPs are
XLA's cost analysis of the same step lowered once (``nan`` where an agent's step is not one
jitted function). Medians of ``--steps`` steps after one warm-up, one process, the same run's
fp32 matmul rate beside them.

    python benchmarks/agent_steps.py [--config urban_cpu.py] [--agents latent_sac,dqn] [--steps 10] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))   # run from anywhere

from benchmarks.train_step import flops_of, matmul_gflops, random_batch  # noqa: E402
from jax_interp_drive import algorithms, envs, train_state  # noqa: E402
from jax_interp_drive.baselines import dqn  # noqa: E402
from jax_interp_drive.experiment import EnvSpec, add_policy_observations  # noqa: E402

AGENTS = ("latent_sac", "dqn", "ddpg", "td3", "sac", "sac_state")


def experiment_config(name: str):
    """The config of `experiments/<name>` (e.g. urban_cpu.py), resolved."""
    import importlib
    module = importlib.import_module(f"experiments.{Path(name).stem}")
    return module.get_config()


def agent_batch(env: EnvSpec, group, agent: str, seed: int = 0) -> dict:
    """`train_step.random_batch` for the agent's group, with DQN's actions from its action set."""
    batch = random_batch(group, env.shapes, env.action_dim, seed)
    if agent == "dqn":
        rng = np.random.default_rng(seed)
        batch["action"] = np.asarray(dqn.ACTIONS[rng.integers(0, dqn.NUM_ACTIONS, batch["reward"].shape)], np.float32)
    batch["is_truncated"] = np.zeros_like(batch["is_first"])
    batch["is_first"][:, 0] = True
    return batch


def bench_agent(config, agent: str, steps: int) -> dict:
    """Builds one agent from `config` and times its train step."""
    config = config.copy_and_resolve_references()
    config.agent = agent
    add_policy_observations(config)
    env = envs.make_env(config.env)
    spec = EnvSpec.of(env)
    env.close()
    group = config[agent]
    module = algorithms.get(agent)
    state = module.init(jax.random.key(0), group, spec.shapes, spec.action_dim)
    batch = agent_batch(spec, group, agent)
    try:        # XLA's FLOP count of the step as one jitted function, where it is one
        flops = flops_of(jax.jit(module.train_step).lower(state, train_state.validate_batch(state, batch),
                                                          jax.random.key(1)).compile())
    except Exception:   # noqa: BLE001 (host-side code inside the step: no single program to count)
        flops = float("nan")
    start = time.perf_counter()
    state, metrics = module.train_step(state, batch, jax.random.key(1))   # compile + warm-up
    jax.block_until_ready(metrics)
    compile_seconds = time.perf_counter() - start
    times = []
    for step in range(steps):
        start = time.perf_counter()
        state, metrics = module.train_step(state, batch, jax.random.key(2 + step))
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    parameters = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state) if hasattr(x, "shape")
                     and np.issubdtype(x.dtype, np.floating))
    return dict(agent=agent, batch_size=int(group.batch_size), seq_len=int(group.seq_len),
                inputs=sorted(spec.shapes), seconds_per_step=seconds, seconds_all=times,
                compile_seconds=compile_seconds, xla_counted_flops=flops,
                gflops_per_second=flops / seconds / 1e9, float_state_numbers=parameters)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="urban_cpu.py", help="an experiment config under experiments/")
    parser.add_argument("--agents", default=",".join(AGENTS), help=f"comma-separated subset of {AGENTS}")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per agent")
    parser.add_argument("--json", type=Path, help="write the results to this path")
    args = parser.parse_args()
    agents = [a for a in args.agents.split(",") if a]
    unknown = sorted(set(agents) - set(AGENTS))
    if unknown:
        parser.error(f"unknown agents {unknown}; choose from {AGENTS}")
    config = experiment_config(args.config)
    load_before = os.getloadavg()[0]
    peak = matmul_gflops()
    rows = [bench_agent(config, agent, args.steps) for agent in agents]
    print(f"{'agent':<11} {'batch':>9} {'s/step':>8} {'compile s':>9} {'GFLOP':>7} {'GFLOP/s':>8} {'÷ matmul':>8}")
    for row in rows:
        print(f"{row['agent']:<11} {row['batch_size']:>4}x{row['seq_len']:<4} {row['seconds_per_step']:>8.3f} "
              f"{row['compile_seconds']:>9.1f} {row['xla_counted_flops'] / 1e9:>7.2f} "
              f"{row['gflops_per_second']:>8.1f} {row['gflops_per_second'] / peak:>8.2f}")
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"fp32 matmul {peak:.1f} GFLOP/s; peak host memory (ru_maxrss): {peak_mib:.0f} MiB; "
          f"1-minute load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(dict(config=args.config, cpu=platform.processor() or platform.machine(),
                                             jax=jax.__version__, load_average=[load_before, os.getloadavg()[0]],
                                             matmul_gflops_per_second=peak, peak_rss_mib=peak_mib,
                                             agents=rows), indent=2))


if __name__ == "__main__":
    main()
