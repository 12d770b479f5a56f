"""pyproject.toml: a torch range that keeps the installed torch, an SPDX licence with its file,
py.typed shipped, `python -m photoreg`. Oracles: packaging's PEP 440 specifiers and the files."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
packaging = pytest.importorskip("packaging.requirements", reason="packaging is not installed")


def _project():
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def test_torch_is_a_range_that_keeps_the_installed_torch():
    import torch
    from packaging.requirements import Requirement
    from packaging.version import Version

    reqs = [Requirement(r) for r in _project()["project"]["dependencies"]]
    spec = next(r.specifier for r in reqs if r.name == "torch")
    assert not any(s.operator in ("==", "===") for s in spec), f"torch is pinned: {spec}"
    installed = Version(torch.__version__)  # e.g. 2.13.0+cpu: the local label must not matter
    assert spec.contains(Version(installed.public), prereleases=True)
    assert spec.contains(Version("2.13.0")) and spec.contains(Version("2.14.1"))


def test_licence_and_typing_metadata():
    proj = _project()["project"]
    assert proj["license"] == "MIT"
    assert proj["license-files"] == ["LICENSE"]
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("MIT License") and "photoreg contributors" in text
    assert not any(c.startswith("License ::") for c in proj["classifiers"])  # PEP 639: the expression only
    assert (REPO / "photoreg" / "py.typed").is_file()
    assert "py.typed" in _project()["tool"]["setuptools"]["package-data"]["photoreg"]
    assert (REPO / "photoreg" / "__main__.py").is_file()
