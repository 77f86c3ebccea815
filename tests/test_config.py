"""Typed configs from TOML recipes with CLI overrides and clear errors."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from geoworld_cli.config import build_config, check, load_recipe, recipe_section
from geoworld_cli.errors import ConfigError


@dataclass
class Demo:
    lr: float = 1e-3
    steps: int = 10
    geometry: Literal["hyperbolic", "euclidean"] = "hyperbolic"
    horizons: list[int] = field(default_factory=lambda: [3, 4])
    out: Path | None = None
    verbose: bool = False

    def validate(self) -> None:
        check(self.lr > 0, "lr", self.lr, "a positive number")


def test_recipe_values_and_overrides(tmp_path: Path):
    p = tmp_path / "r.toml"
    p.write_text('[demo]\nlr = 0.01\nsteps = 5\nhorizons = [3, 6]\nout = "x"\n[other]\nk = 1\n')
    section = recipe_section(load_recipe(p), "demo", str(p))
    cfg = build_config(Demo, section, {"steps": 7, "geometry": None}, source=str(p))
    assert cfg == Demo(lr=0.01, steps=7, horizons=[3, 6], out=Path("x"))
    assert isinstance(cfg.lr, float)


def test_unknown_key_lists_allowed_keys():
    with pytest.raises(ConfigError) as e:
        build_config(Demo, {"stpes": 3}, source="r.toml", section="demo")
    msg = str(e.value)
    assert "r.toml [demo]" in msg and "'stpes'" in msg and "geometry, horizons, lr" in msg


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ({"steps": "ten"}, "expected an integer"),
        ({"steps": 2.5}, "expected an integer"),
        ({"lr": "fast"}, "expected a number"),
        ({"geometry": "spherical"}, "expected one of 'hyperbolic', 'euclidean'"),
        ({"horizons": 3}, "expected a list"),
        ({"verbose": 1}, "expected true or false"),
        ({"lr": -1.0}, "invalid lr = -1.0: expected a positive number"),
    ],
)
def test_bad_values_name_key_value_and_expectation(values, expected):
    with pytest.raises(ConfigError, match=expected.replace("(", r"\(")):
        build_config(Demo, values, source="cfg")


def test_invalid_toml_and_missing_file(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[demo\nlr = ")
    with pytest.raises(ConfigError, match="bad.toml: invalid TOML"):
        load_recipe(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_recipe(tmp_path / "none.toml")


def test_top_level_scalar_is_an_error():
    with pytest.raises(ConfigError, match="outside any table"):
        recipe_section({"lr": 1.0}, "demo", "r.toml")
