"""The installable packages are every package of the source tree (a non-editable install once
lacked porenet.contacts: the pyproject listed its packages by hand)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

pytest.importorskip("setuptools")  # (not in Python 3.12 venvs by default)
from setuptools import find_namespace_packages  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_package_discovery_finds_every_package_of_the_tree():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    find = cfg["packages"]["find"]
    assert find["namespaces"] is True  # what setuptools does, and what is checked here
    found = set(find_namespace_packages(where=str(ROOT), include=find["include"]))
    tree = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("stokes_cell", "porenet", "verification")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert "porenet.contacts" in tree
    assert tree <= found and found - tree == {"porenet.data"}
    assert "data/*.json" in cfg["package-data"]["porenet"]
    assert sorted((ROOT / "porenet" / "data").glob("*.json"))
