"""The training schedule: when the loop acts at random, pre-trains the model, trains, evaluates,
checkpoints and logs, from the experiment config's ``train`` and ``eval`` groups and the agent's
``model_pretrain_steps``. Every count is in environment steps stored, except the updates."""

from __future__ import annotations

import dataclasses

import ml_collections


@dataclasses.dataclass(frozen=True)
class Schedule:
    """The loop's cadences (:meth:`from_config`)."""

    total_steps: int           # environment steps of the run
    random_steps: int          # uniform-random actions before the policy acts (actors share them)
    learning_starts: int       # no train step before this many environment steps
    train_every: int           # environment steps per train iteration
    updates_per_step: int      # train steps per train iteration
    pretrain_steps: int        # model-only steps before the first train step (SLAC's initial_learning_steps)
    eval_every: int
    checkpoint_every: int
    log_every: int             # a train/ line at the first train step of every log_every steps

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> Schedule:
        train = config.train
        return cls(total_steps=train.total_steps, random_steps=train.random_steps,
                   learning_starts=train.learning_starts, train_every=train.train_every,
                   updates_per_step=train.updates_per_step,
                   pretrain_steps=int(config[config.agent].get("model_pretrain_steps", 0)),
                   eval_every=config.eval.every, checkpoint_every=train.checkpoint_every,
                   log_every=train.log_every)

    def explores(self, step: int) -> bool:
        """Whether the step after `step` takes a random action (inline: the random phase)."""
        return step < self.random_steps

    def trains(self, step: int) -> bool:
        """Whether a train iteration is due at `step` (given a replay that can sample)."""
        return step >= self.learning_starts and step % self.train_every == 0

    def evaluates(self, step: int) -> bool:
        return step % self.eval_every == 0

    def checkpoints(self, step: int) -> bool:
        return step % self.checkpoint_every == 0

    def logs(self, step: int) -> bool:
        """Whether the train step at `step` writes a train/ line."""
        return step % self.log_every < self.train_every
