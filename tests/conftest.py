"""Shared fixtures: paths of the repository's problems and their models."""

from __future__ import annotations

from pathlib import Path

import pytest

from casadical.model import load_model

REPO_ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = REPO_ROOT / "problems"


def erd_robots() -> Path | None:
    """example-robot-data's ``robots/`` folder (the test extra installs it as a cmeel package), or None."""
    import sysconfig

    for base in {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}:
        p = Path(base) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if p.is_dir():
            return p
    return None


def erd_urdf(rel: str) -> Path:
    """A URDF of example-robot-data (``rel`` below ``robots/``); the calling test is skipped without it."""
    root = erd_robots()
    if root is None or not (root / rel).is_file():
        pytest.skip("example-robot-data (test extra) not installed")
    return root / rel


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding ``casadical/`` and ``problems/``)."""
    return REPO_ROOT


@pytest.fixture(scope="session")
def problems_path() -> Path:
    """The repository's ``problems/`` folder."""
    return PROBLEMS


@pytest.fixture(scope="session")
def puma_model():
    """The PUMA 560 model of appendix B.3."""
    return load_model(PROBLEMS / "puma560" / "model.txt")


@pytest.fixture(scope="session")
def gmf_model():
    """The perturbed GMF SR-110 model of appendix B.2."""
    return load_model(PROBLEMS / "gmf_sr110" / "model.txt")


@pytest.fixture(scope="session")
def arm7_model():
    """The 7-joint arm defined for casadical."""
    return load_model(PROBLEMS / "arm7" / "model.txt")


@pytest.fixture(scope="session")
def dask_cluster():
    """A Dask ``LocalCluster`` with 2 worker processes (1 thread each), shared by the tests that need one."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
    )
    try:
        yield cluster
    finally:
        cluster.close()
