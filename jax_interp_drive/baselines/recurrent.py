"""Pieces shared by the recurrent baselines (DQN, DDPG, TD3, SAC).

Every baseline has one recurrent encoder — a per-sensor ``Encoder64`` for each input and a
``MeasurementEncoder`` for each measurement (the speedometer, as the latent agent reads it), features
summed, concatenated with the previous action, then an LSTM (40) and a Dense (100, relu) — and
small heads on its output. The encoder is trained by the TD loss of the critic (Q-network); actor
heads read its features through ``stop_gradient`` (as in SAC-AE / DrQ-v2 and as the latent SAC
agent reads its latent). Target networks are Polyak copies of the encoder and the heads. The state
is the shared ``train_state.AgentState``: the encoder lives in the critic's train state
(``critic.params["encoder"]``), trained with its heads by one optimizer.

Training follows the step convention of CONTRIBUTING.md: the encoder runs over a window
(B, T+1) with ``jax.lax.scan`` (``nn.scan``), from a zero carry that is reset where ``is_first``;
the TD update uses the last transition ``(h[T-1], action[T], reward[T], h[T])``, discount
``gamma · (1 − is_terminal[T])`` and weight 0 where ``is_first[T]``. The online encoder runs over
steps 0..T−1 (for h[T−1]), the target encoder over 0..T (for h̄[T]).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import struct

from jax_interp_drive.config import merge_config
from jax_interp_drive.networks import (ENCODER_CHANNELS, Encoder64, MeasurementEncoder, check_channels,
                                       check_conv_backend, compute_dtype)
from jax_interp_drive.sac import weighted_mean
from jax_interp_drive.train_state import AgentState, validate_act_inputs

CAPABILITIES: frozenset[str] = frozenset()  # acting and training only: no decoder, no model
TD_LOSSES = ("huber", "squared")

Carry = tuple[jax.Array, jax.Array]  # LSTM (c, h), each (..., lstm_size)


def base_config() -> ml_collections.ConfigDict:
    """Settings every baseline shares (paper: batch 256, 11-step windows, LSTM 40, Dense 100)."""
    return ml_collections.ConfigDict({
        "inputs": ("camera", "lidar"),  # observation names encoded (features summed)
        "measurements": (),  # float32 vector observations (e.g. ("speed",)) encoded beside the images
        "image_size": 64,
        "feature_dim": 256,  # Encoder64 output per sensor
        "encoder_channels": ENCODER_CHANNELS,  # Encoder64's stride-2 widths (the paper's)
        "lstm_size": 40,
        "output_dim": 100,  # Dense after the LSTM
        "hidden_dim": 256,  # hidden width of the Q / actor heads
        "compute_dtype": "float32",  # of the conv encoders: float32 | bfloat16
        "conv_backend": "auto",  # of the conv encoders: auto (oneDNN where it loads, else XLA) | xla | onednn
        "batch_size": 256,
        "seq_len": 11,  # T+1
        "gamma": 0.99,
        "tau": 0.005,  # Polyak rate of the target networks
    })


def make_config(defaults: ml_collections.ConfigDict, overrides: Any) -> ml_collections.FrozenConfigDict:
    """Merges ``overrides`` into ``defaults``, checks the shared fields, freezes (hashable, static)."""
    config = merge_config(defaults, overrides)
    if not config.inputs or not all(isinstance(name, str) for name in config.inputs):
        raise ValueError(f"config.inputs must be a non-empty tuple of observation names, got {config.inputs!r}")
    if not all(isinstance(name, str) for name in config.measurements) or set(config.measurements) & set(config.inputs):
        raise ValueError(f"config.measurements must be observation names not in config.inputs, got "
                         f"{config.measurements!r}")
    for name in ("feature_dim", "lstm_size", "output_dim", "hidden_dim", "batch_size"):
        if config[name] < 1:
            raise ValueError(f"config.{name} must be positive, got {config[name]}")
    if config.seq_len < 2:
        raise ValueError(f"config.seq_len must be >= 2 (a window holds a transition), got {config.seq_len}")
    if not 0.0 < config.tau <= 1.0:
        raise ValueError(f"config.tau must be in (0, 1], got {config.tau}")
    if "td_loss" in config and config.td_loss not in TD_LOSSES:
        raise ValueError(f"config.td_loss must be one of {TD_LOSSES}, got {config.td_loss!r}")
    compute_dtype(config.compute_dtype)
    check_conv_backend(config.conv_backend)
    check_channels("config.encoder_channels", config.encoder_channels, len(ENCODER_CHANNELS))
    return ml_collections.FrozenConfigDict(config)


def input_spec(config: ml_collections.FrozenConfigDict,
               observation_spec: Mapping[str, tuple[int, ...]]) -> dict[str, tuple[tuple[int, ...], Any]]:
    """name -> (shape, dtype) of what the encoder reads: ((S, S, 3), uint8) per input sensor,
    S = image_size, and ((M,), float32) per measurement; ValueError when one is missing from
    ``observation_spec`` or has another shape."""
    expected = (config.image_size, config.image_size, 3)
    for name in (*config.inputs, *config.measurements):
        if name not in observation_spec:
            raise ValueError(f"input '{name}' is not in the observation spec (has: {sorted(observation_spec)})"
                             + (" (env.measurements turns it on)" if name in config.measurements else ""))
    for name in config.inputs:
        if tuple(observation_spec[name]) != expected:
            raise ValueError(f"observation '{name}' has shape {tuple(observation_spec[name])}, expected {expected}")
    for name in config.measurements:
        if len(observation_spec[name]) != 1:
            raise ValueError(f"measurement '{name}' must be a vector (M,), has shape {tuple(observation_spec[name])}")
    return {**{name: (expected, jnp.uint8) for name in config.inputs},
            **{name: (tuple(observation_spec[name]), jnp.float32) for name in config.measurements}}


class _ResettingLSTM(nn.Module):
    """One LSTM step whose carry is zeroed where ``is_first`` (before reading the input)."""

    features: int

    @nn.compact
    def __call__(self, carry: Carry, inputs: tuple[jax.Array, jax.Array]) -> tuple[Carry, jax.Array]:
        x, is_first = inputs  # (B, D), (B,) bool
        keep = 1.0 - is_first.astype(jnp.float32)[:, None]  # (B, 1)
        carry = jax.tree.map(lambda c: c * keep, carry)
        return nn.OptimizedLSTMCell(self.features, name="cell")(carry, x)


class RecurrentEncoder(nn.Module):
    """Observations and previous actions over time -> recurrent features (B, T, output_dim)."""

    inputs: tuple[str, ...]
    image_size: int
    feature_dim: int
    lstm_size: int
    output_dim: int
    dtype: Any = jnp.float32
    conv_backend: str = "auto"
    encoder_channels: tuple[int, ...] = ENCODER_CHANNELS
    measurements: tuple[str, ...] = ()
    hidden_dim: int = 256  # of the measurement encoders

    @nn.compact
    def __call__(self, carry: Carry, observations: Mapping[str, jax.Array], prev_action: jax.Array,
                 is_first: jax.Array) -> tuple[Carry, jax.Array]:
        """carry (B, L) pair; observations name -> uint8 (B, T, S, S, 3) per input, float32
        (B, T, M) per measurement; prev_action (B, T, A); is_first (B, T) bool -> (final carry,
        features (B, T, output_dim) float32)."""
        embedded = sum(Encoder64(self.image_size, self.feature_dim, self.dtype, self.conv_backend,
                                 tuple(self.encoder_channels), name=f"encoder_{name}")(
            observations[name]) for name in self.inputs)  # (B, T, F)
        for name in self.measurements:
            embedded = embedded + MeasurementEncoder(self.feature_dim, self.hidden_dim, self.dtype,
                                                     name=f"measurement_{name}")(observations[name])
        x = jnp.concatenate([embedded, prev_action.astype(jnp.float32)], axis=-1)  # (B, T, F + A)
        scan = nn.scan(_ResettingLSTM, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=1, out_axes=1)
        carry, hidden = scan(self.lstm_size, name="lstm")(carry, (x, is_first))  # (B, T, L)
        return carry, nn.relu(nn.Dense(self.output_dim, name="output")(hidden))


@functools.cache
def make_encoder(config: ml_collections.FrozenConfigDict) -> RecurrentEncoder:
    """The recurrent encoder of a config, built once per (frozen) config."""
    return RecurrentEncoder(tuple(config.inputs), config.image_size, config.feature_dim, config.lstm_size,
                            config.output_dim, compute_dtype(config.compute_dtype), config.conv_backend,
                            tuple(config.encoder_channels), measurements=tuple(config.measurements),
                            hidden_dim=config.hidden_dim)


def zero_carry(config: ml_collections.FrozenConfigDict, batch_shape: tuple[int, ...] = ()) -> Carry:
    zeros = jnp.zeros(batch_shape + (config.lstm_size,), jnp.float32)
    return zeros, zeros


def init_encoder(key: jax.Array, config: ml_collections.FrozenConfigDict,
                 spec: Mapping[str, tuple[tuple[int, ...], Any]], action_dim: int) -> dict:
    """Encoder parameters from a one-step dummy input; ``spec`` is :func:`input_spec`'s."""
    observations = {name: jnp.zeros((1, 1) + shape, dtype) for name, (shape, dtype) in spec.items()}
    return make_encoder(config).init(key, zero_carry(config, (1,)), observations,
                                     jnp.zeros((1, 1, action_dim)), jnp.zeros((1, 1), bool))


class FilterState(struct.PyTreeNode):
    """What acting carries between steps: the LSTM carry and the exploration-noise state."""

    carry: Carry  # each (lstm_size,)
    noise: jax.Array  # (A,) DDPG's OU / TD3's Gaussian noise; stays zero for DQN and SAC


def initial_filter_state(state: AgentState, batch_shape: tuple[int, ...] = ()) -> FilterState:
    """Zero LSTM carry and zero noise of shape batch_shape + (…,) (``act`` also resets both where
    ``is_first``)."""
    batch_shape = tuple(batch_shape)
    return FilterState(zero_carry(state.config, batch_shape), jnp.zeros(batch_shape + (state.action_dim,), jnp.float32))


def check_act_inputs(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any],
                     prev_action: Any) -> tuple[dict[str, Any], jax.Array]:
    """The host-side check of a baseline's ``act`` inputs (``train_state.validate_act_inputs``
    over every observation the encoder reads, the leading shape of the LSTM carry)."""
    lead = tuple(filter_state.carry[0].shape[:-1])
    return validate_act_inputs(state, observation, prev_action, lead, tuple(state.observations))


def make_act(head: Callable[..., tuple[jax.Array, FilterState]]) -> Callable[..., tuple[jax.Array, FilterState]]:
    """A baseline's ``act(state, filter_state, observation, prev_action, is_first, key,
    deterministic=False)``: the inputs checked on the host (:func:`check_act_inputs`), then one
    jitted core: the encoder's :func:`filter_step` and ``head(state, filter_state, features,
    carry, is_first, key, deterministic) -> (action (..., A), filter state)``."""

    @functools.partial(jax.jit, static_argnames="deterministic")
    def core(state, filter_state, observation, prev_action, is_first, key, deterministic):
        features, carry = filter_step(state.critic.params["encoder"], state.config, filter_state.carry,
                                      observation, prev_action, is_first)
        return head(state, filter_state, features, carry, is_first, key, deterministic)

    def act(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any], prev_action: Any,
            is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
        observation, prev_action = check_act_inputs(state, filter_state, observation, prev_action)
        return core(state, filter_state, observation, prev_action, is_first, key, deterministic=bool(deterministic))

    act.__doc__ = head.__doc__
    return act


class Transition(NamedTuple):
    """The last transition of each window; leading shape (B,)."""

    action: jax.Array  # (B, A): action[T]
    reward: jax.Array  # (B,)
    discount: jax.Array  # (B,) gamma · (1 − is_terminal[T])
    weight: jax.Array  # (B,) 0 where is_first[T]


def last_transition(batch: Mapping[str, jax.Array], gamma: float) -> Transition:
    return Transition(
        action=batch["action"][:, -1].astype(jnp.float32),
        reward=batch["reward"][:, -1].astype(jnp.float32),
        discount=gamma * (1.0 - batch["is_terminal"][:, -1].astype(jnp.float32)),
        weight=1.0 - batch["is_first"][:, -1].astype(jnp.float32))


def window_features(encoder_params: dict, config: ml_collections.FrozenConfigDict,
                    batch: Mapping[str, jax.Array]) -> jax.Array:
    """Runs the encoder over each window from a zero carry -> features (B, T+1, output_dim)."""
    observations = {name: batch[name] for name in (*config.inputs, *config.measurements)}
    carry = zero_carry(config, batch["action"].shape[:1])
    _, features = make_encoder(config).apply(encoder_params, carry, observations, batch["action"],
                                             batch["is_first"])
    return features


def features_at(encoder_params: dict, config: ml_collections.FrozenConfigDict,
                batch: Mapping[str, jax.Array], steps_before_end: int) -> jax.Array:
    """h[T − steps_before_end] (B, output_dim), encoding only the steps up to it: 0 gives h[T],
    1 gives h[T−1] (the last step's images are then never encoded)."""
    length = batch["action"].shape[1] - steps_before_end
    window = {key: batch[key][:, :length] for key in (*config.inputs, *config.measurements, "action", "is_first")}
    return window_features(encoder_params, config, window)[:, -1]


def filter_step(encoder_params: dict, config: ml_collections.FrozenConfigDict, carry: Carry,
                observation: Mapping[str, jax.Array], prev_action: jax.Array,
                is_first: jax.Array) -> tuple[jax.Array, Carry]:
    """One acting step over any leading batch shape N (() for one environment): observation
    name -> uint8 (*N, S, S, 3) per input, float32 (*N, M) per measurement, prev_action (*N, A),
    is_first (*N) -> (features (*N, output_dim), carry); the carry is reset where ``is_first``."""
    lead = jnp.shape(prev_action)[:-1]

    def flat(x):                                              # (*N, ...) -> (N, 1, ...)
        x = jnp.asarray(x)
        return x.reshape((-1, 1) + x.shape[len(lead):])

    observations = {name: flat(observation[name]) for name in (*config.inputs, *config.measurements)}
    flat_carry = jax.tree.map(lambda c: c.reshape(-1, c.shape[-1]), carry)  # (N, L)
    first = flat(jnp.broadcast_to(jnp.asarray(is_first, bool), lead))       # (N, 1)
    flat_carry, features = make_encoder(config).apply(
        encoder_params, flat_carry, observations, flat(jnp.asarray(prev_action, jnp.float32)), first)
    unflat = lambda x: x.reshape(lead + x.shape[-1:])
    return unflat(features[:, 0]), jax.tree.map(unflat, flat_carry)


def td_loss(prediction: jax.Array, target: jax.Array, weight: jax.Array, kind: str) -> jax.Array:
    """Σ over leading critic axes of weighted-mean l(prediction − target); prediction (..., B),
    target and weight (B,); l = Huber (δ = 1) or ½·squared error."""
    error = prediction - jax.lax.stop_gradient(target)
    per_item = optax.huber_loss(error) if kind == "huber" else 0.5 * error ** 2
    per_item = per_item.reshape((-1,) + target.shape)
    return sum(weighted_mean(loss_i, weight) for loss_i in per_item)


def select(condition: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leaf-wise ``where(condition, on_true, on_false)`` over two pytrees of the same structure."""
    return jax.tree.map(lambda a, b: jnp.where(condition, a, b), on_true, on_false)
