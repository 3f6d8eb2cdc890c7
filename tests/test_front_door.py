"""The package's front door: lazy subpackages, the paper-to-entry-point table, and what pyproject installs."""

import importlib
import importlib.util
import os
import re
import subprocess
import sys
import tomllib

import pytest
import setuptools

import obact_jax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Subpackages that resolve only in some setups: kernels/ becomes obact_jax.kernels through pyproject's
# package-dir, so only in an installed (editable or wheel) copy.
NEEDS_INSTALL = {"kernels"}


def test_core_does_not_import_mujoco():
    code = ("import sys, obact_jax; obact_jax.splat.render; obact_jax.geometry.SE3; obact_jax.optim; "
            "obact_jax.vision.SiftMatcher; obact_jax.imitation.transfer_trajectory_ambidextrous; "
            "assert 'mujoco' not in sys.modules, 'mujoco imported'; "
            "obact_jax.sim; assert 'mujoco' in sys.modules; print('ok')")
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "ok"


def test_every_listed_subpackage_resolves_and_dir_lists_them():
    subs = [n for n in obact_jax.__all__ if n != "__version__"]
    assert set(subs) <= set(dir(obact_jax))
    on_disk = {n for n in os.listdir(os.path.join(ROOT, "obact_jax"))
               if os.path.isfile(os.path.join(ROOT, "obact_jax", n, "__init__.py"))} | {"optim"}
    assert on_disk <= set(subs), f"subpackages not on the front door: {on_disk - set(subs)}"
    for name in subs:
        if importlib.util.find_spec(f"obact_jax.{name}") is None:
            assert name in NEEDS_INSTALL, f"obact_jax.{name} is listed but does not exist"
            continue
        assert getattr(obact_jax, name) is importlib.import_module(f"obact_jax.{name}")
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        obact_jax.nope


def test_docstring_table_names_exist():
    imports = re.findall(r"``from (obact_jax[\w.]*) import (\w+)``", obact_jax.__doc__)
    assert len(imports) >= 9
    for module, name in imports:
        assert hasattr(importlib.import_module(module), name), f"{module}.{name}"


def test_pyproject_installs_kernels_under_the_project_and_lists_every_package():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        cfg = tomllib.load(f)
    st = cfg["tool"]["setuptools"]
    assert st["package-dir"] == {"obact_jax.kernels": "kernels"}
    assert os.path.isfile(os.path.join(ROOT, "kernels", "__init__.py"))
    found = set(setuptools.find_packages(ROOT, include=["obact_jax*"]))
    assert set(st["packages"]) == found | {"obact_jax.kernels"}, "pyproject's package list is out of date"
    assert not any(p == "kernels" or p.startswith("kernels.") for p in st["packages"])
    test_extra = " ".join(cfg["project"]["optional-dependencies"]["test"])
    for pkg in ("pytest", "hypothesis", "matplotlib", "h5py"):
        assert pkg in test_extra
