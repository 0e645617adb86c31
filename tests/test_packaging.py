"""What ``pip install .`` installs: the wheel holds every module of the packages and every
file under assets/ (symbols, boards, icons: package data), and neither tests/ nor tools/."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "calibration", "ui", "assets")
SKIP = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", "*.pyc",
                              ".pytest_cache", ".ruff_cache", ".import_linter_cache")


def _repo_files(folder: str, pattern: str = "*") -> set[str]:
    return {p.relative_to(REPO).as_posix() for p in (REPO / folder).rglob(pattern)
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    # built from a copy of the tree: no build/ or egg-info left in the repository, and no
    # stale build/ from an earlier build can hide a missing file
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(REPO, src, ignore=SKIP)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                        "-q", "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    wheels = list((tmp / "dist").glob("omnisurface-*.whl"))
    assert len(wheels) == 1, wheels
    with zipfile.ZipFile(wheels[0]) as z:
        yield z


def test_the_wheel_holds_every_asset_file(wheel):
    assets = _repo_files("assets")
    assert any(a.startswith("assets/symbols/") for a in assets)
    missing = sorted(assets - set(wheel.namelist()))
    assert not missing, f"files under assets/ that do not install: {missing}"


def test_the_wheel_holds_every_module_and_nothing_else(wheel):
    names = set(wheel.namelist())
    modules = set().union(*(_repo_files(pkg, "*.py") for pkg in PACKAGES))
    missing = sorted(modules - names)
    assert not missing, f"modules that do not install: {missing}"
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == set(PACKAGES), f"installed top-level names: {sorted(top)}"   # no tests/, tools/, docs/
    entry_points = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "omnisurface = ui.launcher:main" in wheel.read(entry_points).decode()


def test_assets_are_found_through_the_package():
    from assets import asset_path
    from app.content.render import SYMBOL_DIR

    assert SYMBOL_DIR == asset_path("symbols") == REPO / "assets" / "symbols"
    assert (SYMBOL_DIR / "arrow.json").is_file()
