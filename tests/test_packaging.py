"""Packaging: every package folder is installed, under the name its mapping gives it."""

from __future__ import annotations

import importlib
import tomllib

from conftest import ROOT


def _config():
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]


def _package_folders() -> dict[str, str]:
    """Dotted package name -> folder, for every folder with __init__.py under the mapped roots."""
    cfg = _config()
    roots = {pkg: ROOT / folder for pkg, folder in cfg["package-dir"].items()}
    found = {}
    for pkg, root in roots.items():
        if not (root / "__init__.py").is_file():
            continue
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root)
            if any(part.startswith((".", "__")) for part in rel.parts):
                continue
            name = ".".join((pkg, *rel.parts)) if rel.parts else pkg
            # a sub-folder that has its own mapping is found under that mapping
            found.setdefault(name, str(init.parent.relative_to(ROOT)))
    return found


def test_every_package_folder_is_listed():
    listed = set(_config()["packages"])
    folders = _package_folders()
    assert {"directfusion", "directfusion.fixtures", "directfusion.targets"} <= set(folders)
    missing = sorted(set(folders) - listed)
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {missing} ({[folders[m] for m in missing]})"
    stale = sorted(listed - set(folders))
    assert not stale, f"listed in pyproject.toml but no such package folder: {stale}"


def test_the_three_roots_are_mapped():
    mapping = _config()["package-dir"]
    assert mapping == {"directfusion": "directfusion", "directfusion.fixtures": "fixtures", "directfusion.targets": "targets"}


def test_installed_packages_import_from_this_tree():
    for name, folder in _package_folders().items():
        mod = importlib.import_module(name)
        assert (ROOT / folder).resolve() == __import__("pathlib").Path(mod.__file__).resolve().parent, name


def test_entry_point_and_extras():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert project["scripts"]["directfusion"] == "directfusion.cli.app:entry"
    deps = " ".join(project["dependencies"])
    for d in ("numpy", "scipy", "opencv-contrib-python-headless", "imagecodecs", "torch", "kornia", "trimesh", "pyrealsense2", "pyyaml", "typer", "rich"):
        assert d in deps, d
    extras = project["optional-dependencies"]
    assert any(x.startswith("evo") for x in extras["dev"]) and any(x.startswith("hypothesis") for x in extras["dev"])
    assert any(x.startswith("open3d-cpu") for x in extras["bench"])
