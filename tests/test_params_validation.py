"""Parameter validation: non-finite and absurd numbers, types, memory estimates (issue 12)."""

from __future__ import annotations

import dataclasses
import io
import math
from contextlib import redirect_stderr, redirect_stdout

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from porenet.cli import main as porenet_main
from porenet.errors import InputError, require_int, require_range
from porenet.params import (
    SimulationConfig,
    check_resources,
    config_from_dict,
    memory_estimate,
)

#: every numeric parameter, as a dotted key with its type
NUMERIC = [
    f"{section}.{f.name}"
    for section, params in SimulationConfig().to_dict().items()
    if isinstance(params, dict)
    for f in dataclasses.fields(type(getattr(SimulationConfig(), section)))
    if f.type in ("int", "float")
]


def test_the_numeric_table_covers_every_section():
    assert {k.split(".")[0] for k in NUMERIC} == {
        "grains",
        "fluid",
        "network",
        "flow",
        "dynamics",
        "run",
    }
    assert "network.seed" in NUMERIC and "dynamics.dt" in NUMERIC


@pytest.mark.parametrize("key", NUMERIC)
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_every_numeric_parameter_refuses_nan_and_inf(key, value):
    with pytest.raises(InputError) as err:
        SimulationConfig().with_overrides({key: value})
    assert str(err.value).startswith(f"{key} = ")


@pytest.mark.parametrize("key", NUMERIC)
def test_every_numeric_parameter_refuses_booleans_and_huge_values(key):
    for value in (True, 1e300, 10**400):
        with pytest.raises(InputError, match=key.replace(".", r"\.")):
            SimulationConfig().with_overrides({key: value})


@pytest.mark.parametrize(
    "section, key, value",
    [
        ("dynamics", "adaptive", 2),
        ("dynamics", "adaptive", "maybe"),
        ("dynamics", "adaptive", 0.5),
        ("network", "seed", True),
        ("network", "nx", 8.5),
        ("run", "max_steps", "ten"),
        ("flow", "backend", 1),
        ("dynamics", "contact_rule", ["stop"]),
    ],
)
def test_toml_types_are_checked(section, key, value):
    with pytest.raises(InputError, match=f"{section}.{key}"):
        config_from_dict({section: {key: value}})


def test_valid_spellings_still_work():
    cfg = config_from_dict(
        {"dynamics": {"adaptive": 0}, "network": {"nx": 8.0, "seed": "4"}, "run": {"max_steps": 0}}
    )
    assert cfg.dynamics.adaptive is False and cfg.network.nx == 8 and cfg.network.seed == 4
    assert SimulationConfig().with_overrides({"dynamics.adaptive": "true"}).dynamics.adaptive


def test_require_range_without_upper_bound_refuses_inf_as_its_message_says():
    with pytest.raises(InputError, match=r"x = inf is out of range: allowed \(0, inf\)"):
        require_range("x", math.inf, 0.0, None, low_open=True)
    assert require_range("x", 1e300, 0.0, None) == 1e300
    with pytest.raises(InputError, match="is not a number"):
        require_range("x", "1", 0.0, None)
    with pytest.raises(InputError, match=r"allowed integers in \[1, 3\]"):
        require_int("n", 4, 1, 3)


def test_memory_estimate_refuses_what_does_not_fit():
    small = SimulationConfig().with_overrides({"network.nx": 8, "network.ny": 8})
    assert check_resources(small) == memory_estimate(small)
    huge = SimulationConfig().with_overrides({"network.nx": 100000, "network.ny": 100000})
    with pytest.raises(InputError, match=r"10000000000 grains .* would need about .* GB"):
        check_resources(huge)
    with pytest.raises(InputError, match="simultaneous runs"):
        check_resources(small, runs=10**6)


# -- random --set values: exit 0 or 2, never a traceback -------------------------------------
KEYS = [*NUMERIC, "dynamics.adaptive", "flow.backend", "dynamics.triangulation", "curve"]
KEYS += ["network", "nosuch.key", "network.nosuch", ""]
VALUES = st.one_of(
    st.text(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-(10**30), max_value=10**30).map(str),
    st.sampled_from(["nan", "inf", "-inf", "1e300", "-0", "true", "2", "0.5", "1e-300", "3"]),
)


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(items=st.lists(st.tuples(st.sampled_from(KEYS), VALUES), min_size=1, max_size=2))
def test_random_set_values_exit_0_or_2_never_a_traceback(items):
    """``porenet network`` (one flow solve) on a 4x4 grid with random ``--set`` overrides."""
    argv = ["network", "--grains", "4", "--json"]
    for key, value in items:
        argv += ["--set", f"{key}={value}"]
    err = io.StringIO()
    with redirect_stderr(err), redirect_stdout(io.StringIO()):
        status = porenet_main(argv)
    text = err.getvalue()
    assert status in (0, 2), (argv, text)
    assert "Traceback" not in text
    if status == 2:
        lines = text.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), text


def test_extremely_elongated_grids_are_refused_with_the_allowed_range():
    """4 × 88066 grains made Qhull return a non-manifold triangulation (found by the random
    --set test): the ratio of the sides is bounded, with the range in the message."""
    from porenet.params import MAX_ASPECT_RATIO, NetworkParams

    NetworkParams(nx=4, ny=4 * MAX_ASPECT_RATIO)
    NetworkParams(nx=3 * MAX_ASPECT_RATIO, ny=3)
    for nx, ny in ((4, 88066), (4001, 4)):
        with pytest.raises(
            InputError, match=r"network.ny / network.nx = .* allowed \[1/1000, 1000\]"
        ):
            NetworkParams(nx=nx, ny=ny)
