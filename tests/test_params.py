"""Parameters: porosity ↔ spacing, TOML round trip, overrides, clear errors."""

from __future__ import annotations

import math

import pytest

from porenet.errors import InputError
from porenet.params import (
    MIN_POROSITY,
    SimulationConfig,
    config_to_toml,
    load_config,
    porosity_for_spacing,
    slab_porosity,
    spacing_for_porosity,
)


def test_spacing_and_porosity_are_inverse_and_match_the_slab_definition():
    d = 30e-6
    for phi in (0.5, 0.57, 0.71, 0.8):
        l0 = spacing_for_porosity(phi, d)
        assert porosity_for_spacing(l0, d) == pytest.approx(phi, rel=1e-14)
        n = 40
        assert slab_porosity(n * n, d, n * l0, n * l0) == pytest.approx(phi, rel=1e-14)
    assert spacing_for_porosity(MIN_POROSITY, d) == pytest.approx(d, rel=1e-14)
    assert MIN_POROSITY == pytest.approx(1 - math.pi / 6)


def test_toml_round_trip(tmp_path):
    cfg = SimulationConfig().with_overrides(
        {"network.porosity": 0.8, "network.seed": 7, "dynamics.adaptive": False, "curve": "x.json"}
    )
    path = tmp_path / "c.toml"
    path.write_text(config_to_toml(cfg))
    assert load_config(path) == cfg


@pytest.mark.parametrize(
    "overrides, needle",
    [
        ({"network.porosity": 0.4}, "network.porosity = 0.4 is out of range"),
        ({"network.nx": 2}, "network.nx = 2"),
        ({"grains.diameter": 0.0}, "grains.diameter = 0.0"),
        ({"flow.backend": "lapack"}, "flow.backend = 'lapack'"),
        ({"dynamics.triangulation": "voronoi"}, "dynamics.triangulation = 'voronoi'"),
        ({"run.max_steps": -1}, "run.max_steps = -1"),
        ({"network.colour": 1}, "unknown configuration key 'network.colour'"),
        ({"network.nx": "many"}, "not a valid int"),
    ],
)
def test_bad_values_name_the_value_and_range(overrides, needle):
    with pytest.raises(InputError, match=None) as err:
        SimulationConfig().with_overrides(overrides)
    assert needle in str(err.value)


def test_bad_toml_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[network\nnx = 3")
    with pytest.raises(InputError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(InputError, match="does not exist"):
        load_config(tmp_path / "missing.toml")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[solver]\nx = 1\n")
    with pytest.raises(InputError, match="unknown configuration section"):
        load_config(unknown)
