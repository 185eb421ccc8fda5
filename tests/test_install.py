"""pyproject.toml installs what a user imports: every top-level script with a `load` and every package
of the repository, so that `pip install -r requirements.txt -e .` makes them importable from any directory."""

import glob
import os
import tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_pyproject_lists_every_script_and_package():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        setup = tomllib.load(f)["tool"]["setuptools"]
    scripts = sorted(os.path.basename(p)[:-3] for p in glob.glob(os.path.join(ROOT, "pspo_*.py")))
    assert sorted(setup["py-modules"]) == scripts == ["pspo_continuous", "pspo_discrete"]
    assert sorted(setup["packages"]) == ["baselines", "shield"]
    for package in setup["packages"]:  # a package holds the modules a user imports from it
        assert glob.glob(os.path.join(ROOT, package, "*.py"))
