"""The agent's side of the training loop: its state and key stream, train steps on replay
batches, latent-model pre-training, and the finiteness check of each new state before it is used.

A train step's metrics and the finiteness flags of its new state stay on the device until they
are needed (:meth:`Updater.check_pending`): the loop fetches them after dispatching the next step
(overlapping the fetch with it), or at once before the state acts, is pushed to actors, evaluated
or checkpointed. A non-finite metric or state part raises ``FloatingPointError`` naming the step
and the terms; that state is never used or saved.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jax_interp_drive import acting
from jax_interp_drive.logger import Timings
from jax_interp_drive.replay import SIDE_FIELDS
from jax_interp_drive.schedule import Schedule

# (environment step, device metrics, device finite flags) of a train step not yet checked
Pending = tuple[int, dict, dict]


@jax.jit
def finite_parts(state) -> dict[str, jax.Array]:
    """One bool per top-level field of `state` (e.g. '.actor_params'): all its float leaves finite."""
    parts: dict[str, list] = defaultdict(list)
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            parts[jax.tree_util.keystr(path[:1])].append(jnp.all(jnp.isfinite(leaf)))
    return {name: jnp.all(jnp.stack(flags)) for name, flags in parts.items()}


class Updater:
    """The agent state, the run's key stream and the update counters of one run.

    Args:
      algo: the agent module (``algorithms.get(config.agent)``); config: the experiment config.
      schedule: the loop's schedule (``pretrain_steps``).
      learner: ``sharding.make_learner``'s (``train_step``, ``place_state``, ``local_batch_size``).
      state: the initial agent state (placed by ``learner``); key: the run's key.
      timings: the loop's seconds per phase.
      latest_checkpoint: the step of the latest checkpoint (named when training diverges).
    """

    def __init__(self, algo, config: ml_collections.ConfigDict, schedule: Schedule, learner, state,
                 key: jax.Array, timings: Timings, latest_checkpoint: Callable[[], int | None]):
        self.algo, self.agent, self.agent_config = algo, config.agent, config[config.agent]
        self.schedule, self.learner, self.timings = schedule, learner, timings
        self.state, self.key, self.latest_checkpoint = state, key, latest_checkpoint
        self.transfer_guard = config.train.get("transfer_guard", "disallow")   # absent in old runs
        self.updates = 0                       # train steps done
        self.pretrain_updates = 0              # model-only steps done
        self.pending: Pending | None = None    # the latest train step, unchecked

    def state_dict(self) -> dict:
        """The key (as data) and the update counters, for a checkpoint's host state."""
        return {"key": np.asarray(jax.device_get(jax.random.key_data(self.key))),
                "updates": self.updates, "pretrain_updates": self.pretrain_updates}

    def restore(self, agent_state, key_data: np.ndarray, updates: int, pretrain_updates: int) -> None:
        """The state of a checkpoint (placed by the learner), its key and counters."""
        self.state = self.learner.place_state(agent_state)
        self.key = jax.random.wrap_key_data(jax.device_put(key_data))
        self.updates, self.pretrain_updates = updates, pretrain_updates

    def guard(self):
        """``jax.transfer_guard`` at ``train.transfer_guard``: with "disallow", any host<->device
        copy besides the explicit batch, policy inputs and action is an error."""
        return jax.transfer_guard(self.transfer_guard)

    def next_key(self) -> jax.Array:
        """The key to use now, split off the run's key stream (on the device)."""
        with self.guard():
            self.key, key = acting.split_key(self.key)
        return key

    def train_iteration(self, replay) -> dict:
        """One jitted train step on a fresh replay batch; returns the (device) metrics. The new
        state is unchecked (see :meth:`train`)."""
        with self.timings("sample"):
            batch = replay.sample(self.learner.local_batch_size(self.agent_config.batch_size))
            for name in SIDE_FIELDS:                     # bookkeeping, not a training input
                batch.pop(name, None)
        with self.timings("train"), self.guard():       # the batch is the one transfer
            self.state, metrics = self.learner.train_step(self.state, batch, self.next_key())
        self.updates += 1
        return metrics

    def train(self, replay, step: int) -> Pending | None:
        """A train step at environment step `step` whose check is deferred; returns the step it
        displaces from `pending` (for :meth:`check_pending`), if any."""
        metrics = self.train_iteration(replay)
        with self.timings("train"), self.guard():
            finite = finite_parts(self.state)
        previous, self.pending = self.pending, (step, metrics, finite)
        return previous

    def check_pending(self, pending: Pending | None = None) -> tuple[int, dict[str, float]] | None:
        """Fetches and checks a train step (default: the latest unchecked one, which is then
        cleared); returns (its environment step, its float metrics), or None if none is pending."""
        if pending is None:
            pending, self.pending = self.pending, None
            if pending is None:
                return None
        step, metrics, finite = pending
        with self.timings("train"):              # waits for that step's computation
            metrics, finite = jax.device_get((metrics, finite))
        metrics = {k: float(v) for k, v in metrics.items()}
        bad = sorted(k for k, v in metrics.items() if not np.isfinite(v))
        bad += [f"state{name}" for name, ok in sorted(finite.items()) if not ok]
        if bad:
            latest = self.latest_checkpoint()
            raise FloatingPointError(
                f"training diverged at step {step} (train step {self.updates}): non-finite "
                f"{', '.join(bad)}; this state was not used or saved"
                + (f", the latest checkpoint (step {latest}) is finite" if latest is not None else ""))
        return step, metrics

    def pretrain_model(self, replay, step: int, log: Callable[[int, dict], None]) -> None:
        """``model_pretrain_steps`` (agent config) latent-model-only updates on the data stored so
        far (the random phase), before the first SAC update: SLAC's ``initial_learning_steps``
        (the paper's code sets 0). Progress is printed; the last step's metrics go to `log` at
        environment step `step` (so a resume drops them with the other lines after its checkpoint)."""
        total = self.schedule.pretrain_steps
        if self.pretrain_updates >= total:
            return
        if "model_train_step" not in self.algo.CAPABILITIES:
            raise ValueError(f"{self.agent}.model_pretrain_steps={total} needs an agent with a "
                             f"latent model; '{self.agent}' has none")
        log_every = max(1, total // 20)
        while self.pretrain_updates < total:
            with self.timings("sample"):
                batch = replay.sample(self.agent_config.batch_size)
            with self.timings("pretrain"), self.guard():
                train_key = self.next_key()
                self.state, metrics = self.algo.model_train_step(self.state, jax.device_put(
                    {k: v for k, v in batch.items() if k not in SIDE_FIELDS}), train_key)
            self.pretrain_updates += 1
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            bad = sorted(k for k, v in metrics.items() if not np.isfinite(v))
            if bad:             # the state is not used to act nor saved
                raise FloatingPointError(
                    f"training diverged at step {step} (pre-training step "
                    f"{self.pretrain_updates}): non-finite {', '.join(bad)}; this state was not "
                    f"used or saved")
            if self.pretrain_updates == total:
                log(step, {**metrics, "updates": float(total)})
            if self.pretrain_updates % log_every == 0 or self.pretrain_updates == total:
                print(f"model pre-training {self.pretrain_updates}/{total}: "
                      f"elbo={metrics['model/elbo']:.1f}", flush=True)
