"""The state every agent trains: one :class:`TrainState` per network in one :class:`AgentState`,
and the host-side check of a train step's batch.

A network's ``TrainState`` holds its parameters and Adam state; ``apply_gradients`` is its whole
update (one call). The optimizer is built once per learning rate (:func:`adam`, cached) and looked
up, never rebuilt inside a step; the state keeps only the rate, so it stays plain, picklable data
and two states built alike have the same tree structure (one compilation).

Every agent (latent SAC, the state oracle, DQN, DDPG, TD3, recurrent SAC) uses the same
:class:`AgentState`: ``critic`` (the critic or Q-network; with the recurrent encoder for the
baselines), ``actor``, ``alpha`` (log α of SAC) and ``model`` (the latent model), each a
``TrainState`` or None where the agent has no such network, ``target`` (Polyak copies by network
name), the step count and the static settings.

A batch follows the step convention (CONTRIBUTING.md): ``(batch_size, seq_len, ...)`` arrays of
the observations the agent reads, ``action`` float32 (…, A), ``reward`` float32 and the bool flags
``is_first`` / ``is_terminal`` (``is_truncated`` bootstraps and is not read). Every agent checks it
on the host, before its jitted update, with :func:`validate_batch`; its ``act`` checks one
step's inputs with :func:`validate_act_inputs` before its jitted core.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

UPDATE_FLAGS = ("is_first", "is_terminal")   # the bool flags of a batch an update reads


@functools.cache
def adam(learning_rate: float) -> optax.GradientTransformation:
    """Adam at ``learning_rate``, built once per rate for the whole process."""
    return optax.adam(learning_rate)


class TrainState(flax.struct.PyTreeNode):
    """One network's parameters and Adam state."""

    params: Any
    opt_state: Any
    learning_rate: float = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, params: Any, learning_rate: float) -> TrainState:
        return cls(params, adam(float(learning_rate)).init(params), float(learning_rate))

    def apply_gradients(self, grads: Any) -> TrainState:
        """One Adam step on ``grads`` (a tree like ``params``)."""
        updates, opt_state = adam(self.learning_rate).update(grads, self.opt_state, self.params)
        return self.replace(params=optax.apply_updates(self.params, updates), opt_state=opt_state)


class AgentState(flax.struct.PyTreeNode):
    """Everything an agent's train step changes, plus static settings (part of the tree structure)."""

    critic: TrainState
    actor: TrainState | None
    alpha: TrainState | None       # params: log α, () float32
    model: TrainState | None
    target: dict                   # network name -> Polyak copy of its params
    step: jax.Array                # () int32, number of train steps done
    config: ml_collections.FrozenConfigDict = flax.struct.field(pytree_node=False)
    observation_spec: tuple = flax.struct.field(pytree_node=False)  # ((name, shape, dtype name), ...)
    action_dim: int = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, config: ml_collections.ConfigDict, observations: Mapping[str, tuple[tuple[int, ...], Any]],
               action_dim: int, critic: TrainState, actor: TrainState | None = None,
               alpha: TrainState | None = None, model: TrainState | None = None,
               targets: tuple[str, ...] = ("critic",)) -> AgentState:
        """A fresh state whose ``targets`` networks start as copies of their parameters;
        ``observations``: name -> (shape, dtype) of what the agent reads."""
        networks = {"critic": critic, "actor": actor}
        return cls(critic=critic, actor=actor, alpha=alpha, model=model,
                   target={name: jax.tree.map(jnp.copy, networks[name].params) for name in targets},
                   step=jnp.zeros((), jnp.int32), config=ml_collections.FrozenConfigDict(config),
                   observation_spec=tuple((name, tuple(shape), jnp.dtype(dtype).name)
                                          for name, (shape, dtype) in observations.items()),
                   action_dim=int(action_dim))

    @property
    def observations(self) -> dict[str, tuple[tuple[int, ...], jnp.dtype]]:
        """name -> (per-step shape, dtype) of the observations the agent reads."""
        return {name: (shape, jnp.dtype(dtype)) for name, shape, dtype in self.observation_spec}


def observation_shapes(observation_spec: Any) -> dict[str, tuple[int, ...]]:
    """name -> shape of an observation spec: a mapping of shapes or a gymnasium Dict space."""
    spaces = getattr(observation_spec, "spaces", observation_spec)
    if not isinstance(spaces, Mapping):
        raise ValueError(f"observation_spec must map names to shapes; got {type(observation_spec).__name__}")
    return {name: tuple(getattr(value, "shape", value)) for name, value in spaces.items()}


def validate_batch(state: AgentState, batch: Mapping[str, Any]) -> dict[str, Any]:
    """Checks keys, shapes and dtypes of a train step's batch on the host (no device transfer)
    against the state's observations and its config's ``(batch_size, seq_len)``; returns the
    entries the update reads (extra keys are dropped). ValueError names the first problem."""
    lead = (state.config.batch_size, state.config.seq_len)
    spec = {name: (lead + shape, dtype) for name, (shape, dtype) in state.observations.items()}
    spec.update(action=(lead + (state.action_dim,), jnp.float32), reward=(lead, jnp.float32))
    spec.update({name: (lead, jnp.bool_) for name in UPDATE_FLAGS})
    missing = [name for name in spec if name not in batch]
    if missing:
        raise ValueError(f"batch is missing {missing} (needs {list(spec)})")
    for name, (shape, dtype) in spec.items():
        value = batch[name]
        if tuple(value.shape) != shape or jnp.dtype(value.dtype) != jnp.dtype(dtype):
            raise ValueError(f"batch['{name}'] must be {jnp.dtype(dtype)} of shape {shape}; got "
                             f"dtype {value.dtype}, shape {tuple(value.shape)}")
    return {name: batch[name] for name in spec}


def validate_act_inputs(state: AgentState, observation: Mapping[str, Any], prev_action: Any,
                        lead: tuple[int, ...], names: tuple[str, ...]) -> tuple[dict[str, Any], jax.Array]:
    """Checks one acting step's inputs on the host: ``observation[name]`` of each of ``names``
    has the state's dtype and shape ``lead + (per-step shape)``, ``prev_action`` is
    ``lead + (A,)``. Returns (the named observations, prev_action as float32); ValueError names
    the first problem."""
    for name in names:
        if name not in observation:
            raise ValueError(f"observation is missing '{name}'")
        shape, dtype = state.observations[name]
        value = observation[name]
        if tuple(value.shape) != lead + shape or value.dtype != dtype:
            raise ValueError(f"observation['{name}'] must be {jnp.dtype(dtype)} {lead + shape}, got "
                             f"{value.dtype} {tuple(value.shape)}")
    if tuple(jnp.shape(prev_action)) != lead + (state.action_dim,):
        raise ValueError(f"prev_action must have shape {lead + (state.action_dim,)}, got {jnp.shape(prev_action)}")
    return {name: observation[name] for name in names}, jnp.asarray(prev_action, jnp.float32)
