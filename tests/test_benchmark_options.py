"""The benchmark scripts' options: ``train_step.py --variant`` builds the config it names."""

import sys
from pathlib import Path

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
