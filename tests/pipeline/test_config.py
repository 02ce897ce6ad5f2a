"""Config validation: types, literals, optionals, tuples, layering and where values came from."""

from dataclasses import dataclass
from typing import Literal

import pytest
import yaml

from pipeline.config import load_config, parse_set
from pipeline.errors import ConfigError


@dataclass(frozen=True)
class Demo:
    method: Literal["savgol", "gaussian"] = "savgol"
    window: int = 5
    sigma: float = 1.0
    size: tuple[int, int] = (64, 48)
    names: tuple[str, ...] = ()
    override: float | None = None
    on: bool = True
    per_file: float | dict[str, float] | None = None


TYPES = {"demo": Demo}


def test_defaults_then_file_then_set(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text("demo:\n  window: 7\n  size: [10, 20]\ninputs:\n  videos: vids\n")
    cfg = load_config(TYPES, files=(config,), sets=("demo.window=9", "demo.sigma=2"))
    params = cfg.sections["demo"]
    assert params.window == 9 and params.sigma == 2.0 and params.size == (10, 20)
    assert cfg.sources["demo.window"] == "--set" and cfg.sources["demo.size"] == str(config)
    assert cfg.inputs["videos"] == tmp_path / "vids"  # relative to the file's folder


@pytest.mark.parametrize(
    ("assignment", "message"),
    [
        ("demo.method=median", "expected one of 'savgol', 'gaussian'"),
        ("demo.window=2.5", "expected an integer, got float"),
        ("demo.window=2.0", "expected an integer, got float"),
        ("demo.window=1e3", "expected an integer, got str"),
        ("demo.sigma=1e-3x", "expected a number, got str"),
        ("demo.sigma=inf", "expected a finite number, got inf"),
        ("demo.sigma=-inf", "expected a finite number, got -inf"),
        ("demo.sigma=nan", "expected a finite number, got nan"),
        ("demo.sigma=.inf", "expected a finite number, got inf"),  # YAML's own spelling
        ("demo.sigma=1e999", "expected a finite number, got inf"),
        ("demo.override=.nan", "expected a finite number, got nan or null"),
        ("demo.window=true", "expected an integer, got bool"),
        ("demo.on=1", "expected true or false"),
        ("demo.size=[1, 2, 3]", "expected a list of 2 values, got 3"),
        ("demo.override=abc", "expected a number, got str or null"),
        ("demo.per_file={a.tif: fast}", r"key 'a.tif': expected a number, got str"),
        ("demo.per_file={3: 100}", "key 3: expected a string, got int"),
        ("other.key=1", "unknown config section 'other'"),
    ],
)
def test_bad_values_name_key_value_and_source(assignment, message):
    with pytest.raises(ConfigError, match=message) as info:
        load_config(TYPES, sets=(assignment,))
    if not assignment.startswith("other"):
        key = assignment.split("=")[0]
        assert f"{key} = " in str(info.value) and "(from --set)" in str(info.value)


def test_optional_and_variadic_tuples():
    cfg = load_config(TYPES, sets=("demo.override=null", "demo.names=[a, b, c]"))
    assert cfg.sections["demo"].override is None
    assert cfg.sections["demo"].names == ("a", "b", "c")
    cfg = load_config(TYPES, sets=("demo.override=3",))
    assert cfg.sections["demo"].override == 3.0


def test_a_number_or_a_mapping_per_file(tmp_path):
    assert load_config(TYPES, sets=("demo.per_file=25",)).sections["demo"].per_file == 25.0
    config = tmp_path / "c.yaml"
    config.write_text("demo:\n  per_file: {a.tif: 100, b: 29.97}\n")
    per_file = load_config(TYPES, files=(config,)).sections["demo"].per_file
    assert per_file == {"a.tif": 100.0, "b": 29.97}


def test_parse_set_reads_values_as_yaml():
    assert parse_set("a.b=3") == ("a", "b", 3)
    assert parse_set("a.b=x=y") == ("a", "b", "x=y")
    with pytest.raises(ConfigError, match=r"expected section\.key=value"):
        parse_set("ab=3")


def test_file_that_is_not_a_mapping(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match=f"config file {bad}: expected a mapping"):
        load_config(TYPES, files=(bad,))


FLOAT_SPELLINGS = ["1e-3", "1E-3", ".001", "0.001", "1.0e-3", "+1e-3", "1_0e-4"]


@pytest.mark.parametrize("text", FLOAT_SPELLINGS)
def test_a_float_takes_every_spelling_float_takes_through_set(text):
    # YAML 1.1 reads 1e-3 and 1E-3 (no dot) as strings
    cfg = load_config(TYPES, sets=(f"demo.sigma={text}", f"demo.override={text}"))
    assert cfg.sections["demo"].sigma == float(text) == pytest.approx(1e-3)
    assert cfg.sections["demo"].override == float(text)
    assert isinstance(cfg.sections["demo"].sigma, float)


@pytest.mark.parametrize("text", FLOAT_SPELLINGS)
def test_a_float_takes_every_spelling_float_takes_in_a_file(tmp_path, text):
    config = tmp_path / "c.yaml"
    config.write_text(f"demo:\n  sigma: {text}\n  override: {text}\n")
    params = load_config(TYPES, files=(config,)).sections["demo"]
    assert params.sigma == params.override == float(text)


@pytest.mark.parametrize(("text", "got"), [("1.5", "float"), ("2.0", "float"), ("1e3", "str")])
def test_an_int_refuses_a_float_in_a_file(tmp_path, text, got):
    config = tmp_path / "c.yaml"
    config.write_text(f"demo:\n  window: {text}\n")
    with pytest.raises(ConfigError) as info:
        load_config(TYPES, files=(config,))
    assert str(info.value) == (
        f"demo.window = {yaml.safe_load(text)!r} (from {config}): expected an integer, got {got}"
    )


def test_an_int_takes_a_quoted_whole_number_and_floats_in_tuples_take_exponents(tmp_path):
    config = tmp_path / "c.yaml"
    config.write_text('demo:\n  window: "7"\n')
    assert load_config(TYPES, files=(config,)).sections["demo"].window == 7

    @dataclass(frozen=True)
    class Rates:
        lrs: tuple[float, ...] = ()

    cfg = load_config({"rates": Rates}, sets=("rates.lrs=[1e-3, 2E-4, .5]",))
    assert cfg.sections["rates"].lrs == (1e-3, 2e-4, 0.5)


def test_dlpose_run_set_takes_an_exponent(toy_registry, capsys):
    from pipeline.cli import main

    assert main(["config", "show", "--set", "total.scale=1e-3"]) == 0
    assert "scale: 0.001" in capsys.readouterr().out


def test_path2pose_train_set_takes_an_exponent(tmp_path):
    """The issue's case: `dlpose path2pose-train ... --set lr_g=1e-3`."""
    from pipeline import registry
    from pipeline.cli import build_parser
    from stages.path2pose.train import _command_params

    argv = ["path2pose-train", "--dataset", str(tmp_path), "--out", str(tmp_path / "out")]
    args = build_parser(registry.load()).parse_args([*argv, "--set", "lr_g=1e-3"])
    assert _command_params(args).lr_g == 1e-3
    args = build_parser(registry.load()).parse_args([*argv, "--set", "epochs=1.5"])
    with pytest.raises(ConfigError, match=r"train-path2pose\.epochs = 1\.5 .*expected an integer"):
        _command_params(args)


def test_a_labs_run_takes_away_every_video_name_the_demo_preset_holds_out():
    """`make refine` / `make reproduce` lay stages/presets/lab.yaml over the preset: with
    PRESET=demo, the demo's test larva (larva_03) must not become a lab's held-out or test video
    (the split would fail: no such video)."""
    from pipeline import registry
    from stages.registry import PRESETS_DIR

    reg = registry.load()
    demo = load_config(reg.param_types(), PRESETS_DIR / "demo.yaml")
    lab = load_config(reg.param_types(), PRESETS_DIR / "demo.yaml", (PRESETS_DIR / "lab.yaml",))
    named = {
        (section, field)
        for section, params in demo.sections.items()
        for field in ("holdout_videos", "test_videos")
        if getattr(params, field, ())
    }
    assert ("windows", "test_videos") in named and ("sample", "holdout_videos") in named
    assert all(getattr(lab.sections[section], field) == () for section, field in named)
    makefile = (PRESETS_DIR.parents[1] / "Makefile").read_text()
    assert "--config stages/presets/lab.yaml" in makefile
