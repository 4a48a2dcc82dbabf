"""The locked set-up: every dependency of pyproject.toml pinned in requirements.lock within its
range, the environment the tests run in installed from it, and a run's config.json recording it."""

import importlib.metadata
import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from arm_idp.config import environment

ROOT = Path(__file__).parents[1]


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, version = re.fullmatch(r"([A-Za-z0-9_.\-]+)==(\S+)", line).groups()
            pins[canonicalize_name(name)] = version
    return pins


def test_every_dependency_is_pinned_within_its_range():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [Requirement(r) for r in
              [*project["dependencies"], *project["optional-dependencies"]["dev"]]]
    pins = _pins()
    for req in wanted:
        if req.marker is not None and not req.marker.evaluate():
            continue  # tomli on Python 3.10 only
        name = canonicalize_name(req.name)
        if name == "torch":  # TORCH_SPEC installs it (CPU or CUDA build)
            assert name not in pins
            continue
        assert name in pins, f"{req.name} is not in requirements.lock"
        assert req.specifier.contains(pins[name], prereleases=True), (req, pins[name])


def test_the_environment_is_the_lock_and_a_run_records_it():
    env = environment()
    pins = _pins()
    installed = {canonicalize_name(k): v for k, v in env["packages"].items()}
    differ = {n: (v, installed.get(n)) for n, v in pins.items() if installed.get(n) != v}
    assert not differ, f"installed differs from requirements.lock (make setup): {differ}"
    assert installed["torch"] == importlib.metadata.version("torch")
    assert env["cpu"] and env["cpu"] != "unknown" and env["python"]
