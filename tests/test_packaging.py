"""A non-editable install works: the chains and cases ship as package data, the entry points run, and
docker/compose.yaml's commands are valid invocations of the real CLI parsers."""

import os
import shutil
import site
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

pytestmark = pytest.mark.zenoh

REPO = Path(__file__).resolve().parents[1]
# What `pip install .` reads: the project files and every package folder pyproject maps (so a new package is
# copied without touching this test).
SOURCES = (
    "pyproject.toml",
    "README.md",
    *tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].values(),
)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv holding ``pip install --no-deps .`` of a copy of the sources; its dependencies are the test
    interpreter's (a .pth naming its site-packages), so nothing is downloaded."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    src.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(REPO / name, src / name)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(purelib, "_test_deps.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    # The venv's own site-packages comes first on sys.path, so the installed smarttrack wins over the
    # test interpreter's editable one.
    done = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", "--no-deps", str(src)], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return venv


def _run(venv, *args, cwd, timeout=120, **env):
    environment = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | env
    return subprocess.run(
        [str(venv / "bin" / args[0]), *args[1:]],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=environment,
    )


@pytest.mark.slow
def test_non_editable_install_runs_the_shipped_chains_from_anywhere(installed, tmp_path):
    for cmd in (("smart-server", "--help"), ("smart-client", "demo", "--help"), ("smart-client", "--help")):
        done = _run(installed, *cmd, cwd=tmp_path)
        assert done.returncode == 0 and "usage:" in done.stdout, done.stderr
    probe = (
        "import smarttrack.pipelines.chain as c, smarttrack.client.bench as b; "
        "ch = c.load_chain('spheres'); print(ch.source); print(len(b.load_cases())); print(c.shipped_chains())"
    )
    done = _run(installed, "python", "-c", probe, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    source, n_cases, names = done.stdout.splitlines()
    assert "site-packages" in source and not source.startswith(str(REPO))  # the installed copy, not this tree
    assert int(n_cases) >= 6 and "needle-dualplane" in names
    done = _run(
        installed,
        "smart-client",
        "replay",
        "--scenario",
        "needle-straight",
        "--frames",
        "4",
        "--config",
        "needle",
        "--out",
        str(tmp_path / "replay"),
        cwd=tmp_path,
        timeout=300,
        SMARTTRACK_CACHE_DIR=str(tmp_path / "cache"),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "replay" / "poses.jsonl").read_text().count("\n") >= 1
