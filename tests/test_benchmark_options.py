"""The benchmark scripts' options and timing: ``train_step.py --variant`` builds the config it names,
its runs are timed round-robin, and ``profile_train_step.py`` counts the paper step's conv work."""

import sys
from pathlib import Path

import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import train_step  # noqa: E402


def test_variant_changes_only_the_named_fields_of_the_cpu_config():
    name, overrides = train_step.parse_variant("wide:image_size=64,encoder_channels=(32, 64, 128, 256)")
    preset = train_step.cpu_preset()
    assert name == "wide"
    assert overrides["image_size"] == 64 and overrides["encoder_channels"] == (32, 64, 128, 256)
    assert {k: v for k, v in overrides.items() if k not in ("image_size", "encoder_channels")} == \
        {k: v for k, v in preset.items() if k not in ("image_size", "encoder_channels")}


@pytest.mark.parametrize("text, message", [
    ("wide:no_such_field=1", "'no_such_field=1' is not one"),
    (":batch_size=16", "expected NAME:FIELD=VALUE"),
    ("wide:batch_size=sixteen", "batch_size='sixteen' is not a Python literal"),
])
def test_bad_variant_names_the_problem(text, message):
    with pytest.raises(SystemExit, match=message):
        train_step.parse_variant(text)


def test_runs_are_timed_round_robin_with_their_state_carried_on(monkeypatch):
    calls = []

    def toy_run(name):
        def compiled(state, batch, key):
            calls.append((name, float(state)))
            return state + batch, {"loss/finite": jnp.float32(1.0)}
        return dict(compiled=compiled, state=jnp.float32(0.0), batch=jnp.float32(1.0),
                    metrics={}, seconds_all=[])

    monkeypatch.setattr(train_step, "matmul_seconds", lambda *args, **kwargs: 0.5)
    runs = [toy_run("a"), toy_run("b")]
    peak = train_step.time_interleaved(runs, steps=3)
    assert calls == [("a", 0.0), ("b", 0.0), ("a", 1.0), ("b", 1.0), ("a", 2.0), ("b", 2.0)]  # round-robin
    assert peak == pytest.approx(2 * 4096**3 / 0.5 / 1e9)
    for run in runs:
        assert len(run["seconds_all"]) == 3 and run["seconds_per_step"] >= 0
        assert run["loss_finite"] == 1.0
        assert not {"compiled", "state", "batch"} & set(run)   # device buffers released


def test_paper_conv_arithmetic_counts_each_layer_once_per_network_that_runs_it():
    """Two variants of one encoder layer are one layer's work, counted for both encoders; a decoder
    layer counts for the three decoders; passes and frame counts are separate work."""
    import profile_train_step

    row = lambda layer, variant, pass_, frames, seconds, gflops: dict(
        layer=layer, variant=variant, dtype="float32", frames=frames, pass_=pass_, seconds=seconds, gflops=gflops)
    rows = [row("enc2 3x3/2", "xla", "fwd", 2464, 0.5, 4.0), row("enc2 3x3/2", "onednn", "fwd", 2464, 0.25, 8.0),
            row("enc2 3x3/2", "xla", "fwd+bwd", 352, 0.1, 10.0), row("dec1 3x3T", "onednn", "fwd+bwd", 352, 0.2, 5.0)]
    assert profile_train_step.conv_gflop(rows) == pytest.approx(2 * 2.0 + 2 * 1.0 + 3 * 1.0)
