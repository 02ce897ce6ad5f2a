"""Config validation: types, literals, optionals, tuples, layering and where values came from."""

from dataclasses import dataclass
from typing import Literal

import pytest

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
        ("demo.window=true", "expected an integer, got bool"),
        ("demo.on=1", "expected true or false"),
        ("demo.size=[1, 2, 3]", "expected a list of 2 values, got 3"),
        ("demo.override=abc", "expected a number, got str or null"),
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
