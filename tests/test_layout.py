"""The dependency rule of DESIGN.md ("Layout"), checked on the source: which project package
may import which. ``follower`` and ``leader`` share only the wire; ``bench`` may use
everything but the command line, which calls into it (no cycle)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "sim", "bridge", "follower", "leader", "study", "sher_teleop", "bench")
MAY_IMPORT = {
    "common": {"common"},
    "sim": {"common", "sim"},
    "bridge": {"common", "bridge"},
    "follower": {"common", "bridge", "follower"},
    "leader": {"common", "bridge", "leader"},
    "study": {"common", "sim", "bridge", "follower", "leader", "study"},
    "bench": {"common", "sim", "bridge", "follower", "leader", "study", "bench"},
    "sher_teleop": set(PACKAGES),
}


def project_imports(path: Path) -> set[str]:
    """The project packages a module imports (at any depth of the module, lazily or not)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found.update(name.split(".")[0] for name in names if name.split(".")[0] in PACKAGES)
    return found


@pytest.mark.parametrize("package", PACKAGES)
def test_each_package_imports_only_what_the_design_allows(package):
    broken = {
        str(path.relative_to(ROOT)): sorted(project_imports(path) - MAY_IMPORT[package])
        for path in sorted((ROOT / package).rglob("*.py"))
    }
    assert {k: v for k, v in broken.items() if v} == {}


def test_the_checker_sees_lazy_imports(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from sher_teleop.tools import x\n    import follower.core\n")
    assert project_imports(module) == {"sher_teleop", "follower"}


def test_an_installed_copy_has_every_package_and_data_file():
    """pyproject's package and data lists cover every package directory and every data file the
    code reads (a non-editable install had lost common/vessels.json and the sub-packages)."""
    import fnmatch
    import tomllib

    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    include = tool["packages"]["find"]["include"]
    for init in ROOT.glob("*/**/__init__.py"):
        name = ".".join(init.parent.relative_to(ROOT).parts)
        if name.split(".")[0] in PACKAGES:
            assert any(fnmatch.fnmatch(name, pattern) for pattern in include), name
    for package in PACKAGES:
        patterns = tool["package-data"].get(package, [])
        for path in (ROOT / package).rglob("*"):
            if path.suffix in (".json", ".toml", ".urdf", ".msg") and "__pycache__" not in path.parts:
                relative = path.relative_to(ROOT / package).as_posix()
                assert any(fnmatch.fnmatch(relative, p) for p in patterns), f"{package}/{relative}"
