"""Where the ``speechact`` packages come from (the metadata is in pyproject.toml).

The design card's top-level folders install under one namespace: ``speechact_root/`` is
``speechact`` itself, ``model/`` is ``speechact.model``, ``driver/`` is ``speechact.driver``, and so
on. Packages are found, not listed: every folder with an ``__init__.py`` below these is a package.
Every other folder (model weights, the viewer, robot descriptions) is package data of the
package above it, declared by the globs in pyproject.toml's ``[tool.setuptools.package-data]``.
"""

from pathlib import Path

from setuptools import setup

ROOT = Path(__file__).resolve().parent
FOLDERS = {
    "speechact": "speechact_root",
    "speechact.model": "model",
    "speechact.driver": "driver",
    "speechact.retarget_robot": "retarget_robot",
    "speechact.sim": "sim",
    "speechact.config": "config",
}


def find_packages() -> list[str]:
    found = []
    for name, folder in FOLDERS.items():
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            rel = init.parent.relative_to(ROOT / folder)
            found.append(".".join([name, *rel.parts]))
    return found


if __name__ == "__main__":  # setuptools runs this file as __main__; tests import FOLDERS
    setup(packages=find_packages(), package_dir=FOLDERS)
