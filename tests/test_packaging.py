"""The package as pip installs it, not the checkout: the wheel holds every package, their JSON data and the shipped
model; installed outside the checkout it finds that model through importlib.resources; and `occupancy serve` without
a model says where to point it (`--model` / `OCCUPANCY_MODEL_DIR`)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
from service_fixtures import free_port

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_MODEL = ROOT / "occupancy" / "models" / "default"
# Top-level folders of a working checkout that are no part of the sources (git's, the venv, data, outputs, caches).
NOT_SOURCES = {
    ".git",
    ".venv",
    "data",
    "runs",
    "reports",
    "build",
    "dist",
    ".pytest_cache",
    ".ruff_cache",
    ".hypothesis",
}


def _copy_sources(dest: Path) -> Path:
    """The checkout without its data and build outputs: a build in the checkout itself would package a stale build/."""

    def ignore(folder: str, names: list[str]) -> set[str]:
        skip = {n for n in names if n == "__pycache__" or n.endswith(".egg-info")}
        return skip | (NOT_SOURCES & set(names) if Path(folder) == ROOT else set())

    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


def _pip(*args: str, cwd: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def _install(wheel: Path, target: Path) -> Path:
    _pip("install", "--no-deps", "--no-compile", "--quiet", "--target", str(target), str(wheel), cwd=target.parent)
    return target


def _run_outside(python_args: list[str], site: Path, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    """This venv's python with only `site` ahead of its own packages, from a folder outside the checkout."""
    environ = {k: v for k, v in os.environ.items() if not k.startswith("OCCUPANCY_") and k != "PYTHONPATH"}
    environ.update(PYTHONPATH=str(site), **env)
    return subprocess.run(
        [sys.executable, *python_args], cwd=cwd, env=environ, capture_output=True, text=True, timeout=180
    )


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    sources = _copy_sources(tmp / "src")
    _pip("wheel", "--no-deps", "--quiet", "-w", str(tmp / "dist"), str(sources), cwd=tmp)
    (built,) = (tmp / "dist").glob("workspace_occupancy-*.whl")
    return built


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    return _install(wheel, tmp_path_factory.mktemp("site") / "lib")


def test_wheel_holds_every_package_its_data_and_the_shipped_model(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = set(setuptools["packages"])
    packages |= {  # every sub-package of the core in the checkout, listed or not
        ".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "occupancy").rglob("__init__.py")
    }
    missing = sorted(p for p in packages if p.replace(".", "/") + "/__init__.py" not in names)
    assert not missing, f"packages not in the wheel: {missing}"
    data = [p for folder in ("sim", "configs") for p in (ROOT / "occupancy" / folder).glob("*.json")]
    manifest = json.loads((SHIPPED_MODEL / "manifest.json").read_text())
    model = [SHIPPED_MODEL / "manifest.json", *(SHIPPED_MODEL / name for name in manifest["files"])]
    assert len(data) >= 3 and len(model) >= 4
    missing = sorted(str(p.relative_to(ROOT)) for p in data + model if str(p.relative_to(ROOT)) not in names)
    assert not missing, f"files not in the wheel: {missing}"


def test_installed_package_finds_and_verifies_its_own_model(site, tmp_path):
    code = (
        "import json, occupancy, occupancy_cli, occupancy_service\n"
        "from occupancy.model_files import DEFAULT_MODEL_DIR, load_manifest\n"
        "m = load_manifest(DEFAULT_MODEL_DIR)\n"
        "print(json.dumps({'package': occupancy.__file__, 'service': occupancy_service.__file__,"
        " 'model_dir': str(DEFAULT_MODEL_DIR), 'name': m['name'], 'version': m['version']}))"
    )
    proc = _run_outside(["-c", code], site, tmp_path)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout)
    for key in ("package", "service", "model_dir"):
        assert Path(found[key]).is_relative_to(site), f"{key} resolved to {found[key]}, not inside {site}"
    shipped = json.loads((SHIPPED_MODEL / "manifest.json").read_text())
    assert (found["name"], found["version"]) == (shipped["name"], shipped["version"])


def test_serve_without_a_model_says_where_to_point_it(wheel, tmp_path):
    site = _install(wheel, tmp_path / "lib")
    shutil.rmtree(site / "occupancy" / "models" / "default")  # as a wheel built without the model files
    serve = ["-m", "occupancy_cli", "serve", "--port", str(free_port()), "--no-warmup"]
    for env in ({}, {"OCCUPANCY_MODEL_DIR": str(tmp_path / "nowhere")}):
        proc = _run_outside(serve, site, tmp_path, **env)
        assert proc.returncode != 0
        assert "manifest.json" in proc.stderr and "--model" in proc.stderr and "OCCUPANCY_MODEL_DIR" in proc.stderr
        expected = Path(env.get("OCCUPANCY_MODEL_DIR") or site / "occupancy" / "models" / "default").resolve()
        assert str(expected) in proc.stderr, proc.stderr
