"""Where the CPU preset's latent-SAC train step spends its time: each part jitted and timed alone.

Parts, at the batch shape of ``experiments/urban_cpu.py`` (its whole ``latent_sac`` group, the
speedometer and SAC's transitions per window included), for each preset (``cpu``: the preset as it is;
``cpu_paper_widths``: the same with the paper's widths and every frame decoded) × conv backend ×
compute dtype:

- ``step``: the whole ``latent_sac.train_step`` (model Adam step + posterior of the other windows + SAC);
- ``model``: the model's Adam step on the ELBO of the first ``model_batch`` windows, and inside it,
  forward + backward w.r.t. the parameters: ``model.encode`` (every input image of M × L frames),
  ``model.posterior`` (the ``lax.scan`` filter over L steps, given the features), ``model.decode``
  (every reconstructed image of the ``decode_frames`` frames per window the ELBO decodes);
- ``rest``: encoder + posterior forward on the other B − M windows (SAC's latents);
- ``sac``: critic, actor and α Adam steps and the Polyak update on the B · K transitions.

The parts overlap (``model`` contains its three sub-parts) and do not add up exactly to ``step``:
XLA fuses across them. Medians of ``--repeats`` runs of ``--steps`` calls each.

    python benchmarks/step_parts.py [--presets cpu,cpu_paper_widths] [--conv xla/float32,onednn/bfloat16] [--steps 10] [--repeats 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from experiments import urban_cpu
from jax_interp_drive import latent_sac, networks, sac, train_state
from jax_interp_drive import latent as latent_model
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from train_step import cpu_preset, cpu_preset_paper_widths, random_batch   # benchmarks/ is on sys.path


PRESETS = {"cpu": cpu_preset, "cpu_paper_widths": cpu_preset_paper_widths}


def preset_state(preset: str, conv_backend: str, compute_dtype: str):
    """A CPU preset's latent-SAC state (``PRESETS``) and one random replay batch of its shape."""
    group = urban_cpu.get_config().latent_sac.copy_and_resolve_references()
    group.update(PRESETS[preset](), conv_backend=conv_backend, compute_dtype=compute_dtype)
    size = group.image_size
    spec = {name: (size, size, 3) for name in SENSOR_NAMES}
    spec.update({name: (1,) for name in group.measurements})
    state = latent_sac.init(jax.random.PRNGKey(0), group, spec, 2)
    batch = random_batch(state.config, spec, 2)
    return state, jax.device_put(train_state.validate_batch(state, batch))


PARTS = ("step", "model", "model.encode", "model.posterior", "model.decode", "rest", "sac")


def parts(state, batch) -> dict:
    """name -> (jitted function of (params/state, key), its first argument)."""
    config = state.config
    m = config.model_batch
    model_batch = jax.tree.map(lambda x: x[:m], batch)
    rest = jax.tree.map(lambda x: x[m:], batch)
    params = state.model.params
    features = latent_model.encode(params, config, model_batch)        # (M, L, F)
    latents, _ = latent_model.posterior(params, config, features, model_batch["action"],
                                        model_batch["is_first"], jax.random.PRNGKey(0))  # (M, L, z)
    full_latents = jnp.concatenate([latents] * (config.batch_size // m + 1))[: config.batch_size]
    transition = sac.window_transitions(full_latents, batch, config.gamma, config.sac_transitions, config.n_step)

    def grad_of(loss):
        return jax.jit(lambda p, key: jax.grad(loss)(p, key))

    def encode_loss(p, key):
        return jnp.sum(latent_model.encode(p, config, model_batch))

    def posterior_loss(p, key):
        out, _ = latent_model.posterior(p, config, features, model_batch["action"], model_batch["is_first"], key)
        return jnp.sum(out)

    decoded = latents[:, : config.decode_frames or latents.shape[1]]  # (M, K, z): the frames the ELBO decodes

    def decode_loss(p, key):
        return sum(jnp.sum(image) for image in latent_model.decode(p, config, decoded).values())

    def rest_forward(p, key):
        feats = latent_model.encode(p, config, rest)
        return latent_model.posterior(p, config, feats, rest["action"], rest["is_first"], key)[0]

    return {  # in the order of PARTS
        "step": (jax.jit(lambda s, key: latent_sac._train_step(s, batch, key)), state),
        "model": (jax.jit(lambda s, key: latent_sac._model_update(s, batch, key)[0]), state),
        "model.encode": (grad_of(encode_loss), params),
        "model.posterior": (grad_of(posterior_loss), params),
        "model.decode": (grad_of(decode_loss), params),
        "rest": (jax.jit(rest_forward), params),
        "sac": (jax.jit(lambda s, key: sac.update(s, transition, key)[0]), state),
    }


def flops(function, argument) -> float:
    """XLA's FLOP count of one call (oneDNN custom calls count 0: use it on the XLA rows)."""
    analysis = function.lower(argument, jax.random.PRNGKey(0)).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list | tuple) else analysis
    return float(analysis.get("flops", float("nan")))


def time_part(function, argument, steps: int, repeats: int) -> float:
    """Median seconds per call (compiled first; the argument is not donated, so it is reused)."""
    jax.block_until_ready(function(argument, jax.random.PRNGKey(0)))
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for step in range(steps):
            out = function(argument, jax.random.PRNGKey(step))
        jax.block_until_ready(out)
        runs.append((time.perf_counter() - start) / steps)
    return statistics.median(runs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--conv", default="xla/float32,onednn/float32,onednn/bfloat16",
                        help="comma-separated conv_backend/compute_dtype pairs")
    parser.add_argument("--presets", default="cpu,cpu_paper_widths", help=f"comma-separated subset of {sorted(PRESETS)}")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows, flop_counts = [], {}
    print(f"{'preset':<17} {'backend':<10} {'dtype':<9} " + " ".join(f"{name:>15}" for name in PARTS)
          + "   (ms; % of step)")
    for preset in args.presets.split(","):
        flop_counts[preset] = {}
        for pair in args.conv.split(","):
            backend, dtype = pair.split("/")
            state, batch = preset_state(preset, backend, dtype)
            functions = parts(state, batch)
            seconds = {name: time_part(fn, arg, args.steps, args.repeats) for name, (fn, arg) in functions.items()}
            counts = flop_counts[preset]
            if not counts:   # the first row's (run it on XLA): the same function on every row
                counts.update({name: flops(fn, arg) for name, (fn, arg) in functions.items()})
            runs_on = networks.resolve_conv_backend(backend, networks.compute_dtype(dtype))
            rows.append(dict(preset=preset, conv_backend=backend, compute_dtype=dtype, runs_on=runs_on,
                             seconds=seconds, gflops_per_second={n: counts[n] / s / 1e9 for n, s in seconds.items()}))
            shown = backend if runs_on == backend else f"{backend}>{runs_on}"
            print(f"{preset:<17} {shown:<10} {dtype:<9} " + " ".join(
                f"{1e3 * s:7.1f} ({100 * s / seconds['step']:4.0f}%)" for s in seconds.values()), flush=True)
            print(f"{'':<17} {'':<10} {'GFLOP/s':<9} " + " ".join(
                f"{counts[n] / s / 1e9:15.1f}" for n, s in seconds.items()), flush=True)
        print(f"{preset}: GFLOP per call (XLA's count): "
              + ", ".join(f"{n} {f / 1e9:.2f}" for n, f in flop_counts[preset].items()))
    if args.json:
        with open(args.json, "w") as file:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, flops=flop_counts, rows=rows),
                      file, indent=1)


if __name__ == "__main__":
    main()
