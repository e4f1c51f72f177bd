"""The package rule: the tracker and the learner never import each other, ``shared/`` (what
both import) imports neither of them, the library (``delta_tracking``) starts the learner as a
process and never imports it, and nothing installed imports ``tools/`` (not installed)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
INSTALLED = ("delta_tracking", "shared", "tracker_proc", "learner_proc")
FORBIDDEN = {
    "tracker_proc": {"learner_proc", "delta_tracking", "tools", "launch"},
    "learner_proc": {"tracker_proc", "delta_tracking", "tools", "launch"},
    "shared": {"tracker_proc", "learner_proc", "delta_tracking", "tools", "launch"},
    "delta_tracking": {"learner_proc", "tools", "launch"},
}


def imported_packages(path: Path) -> set[str]:
    """Top-level names of every module ``path`` imports, at any depth of its code."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" \
                and node.args and isinstance(node.args[0], ast.Constant):
            names.add(str(node.args[0].value).split(".")[0])
    return names


def test_imported_packages_sees_every_form(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import os.path\nfrom a.b import c\n\ndef f():\n    import b\n"
                   "    from c import d\n    importlib.import_module('e.f')\n")
    assert imported_packages(src) == {"os", "a", "b", "c", "e"}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_never_imports_the_other_side(package):
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package} has no modules"
    for path in files:
        bad = imported_packages(path) & FORBIDDEN[package]
        assert not bad, f"{path.relative_to(ROOT)} imports {', '.join(sorted(bad))}"


def test_every_package_is_installed_and_the_tools_are_not():
    text = (ROOT / "pyproject.toml").read_text()
    for package in INSTALLED:
        assert f'"{package}"' in text, f"{package} is missing from pyproject.toml"
    assert '"tools' not in text and "py-modules" not in text  # a top-level tools, launch


def test_the_learner_logs_through_one_function():
    import learner_proc
    import learner_proc.__main__ as main
    from learner_proc.server import LearnerServer

    assert main.log is learner_proc.log
    assert LearnerServer.__init__.__kwdefaults__["log"] is learner_proc.log
