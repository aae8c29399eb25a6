"""The one executor of compare and calibrate-many: in-process, joblib/loky, Dask distributed."""

from __future__ import annotations

import sys

import pandas as pd
import pytest

from casadical import executor
from casadical.studies import compare as C


def _square(x):
    if x == 3:
        raise ValueError("three")
    return x * x


@pytest.mark.parametrize("jobs", [1, 2])
def test_local_yields_every_task_once(jobs):
    got = {d.index: d for d in executor.run_unordered(_square, range(6), jobs=jobs)}
    assert sorted(got) == list(range(6))
    assert {i: d.value for i, d in got.items() if i != 3} == {0: 0, 1: 1, 2: 4, 4: 16, 5: 25}
    assert got[3].value is None and got[3].error == "ValueError: three"


def test_dask_yields_every_task_once(dask_cluster):
    got = {d.index: d for d in executor.run_unordered(_square, range(6), scheduler=dask_cluster.scheduler_address)}
    assert sorted(got) == list(range(6)) and got[5].value == 25 and "three" in got[3].error
    assert "dask scheduler tcp://" in executor.describe(scheduler=dask_cluster.scheduler_address)


def test_scheduler_without_distributed_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(ImportError, match=r"casadical\[distributed\]"):
        list(executor.run_unordered(_square, [1], scheduler="tcp://127.0.0.1:1"))


TIMING = ["time_ms", "wall_ms"]


def test_compare_quick_on_a_cluster_matches_local(dask_cluster):
    design = C.quick_design()
    local = C.run_study(design, jobs=1, progress=False)
    dist = C.run_study(design, progress=False, scheduler=dask_cluster.scheduler_address)
    assert len(local) == 48 and (local.status != "error").all()
    assert_same_science(local, dist)


def assert_same_science(a: pd.DataFrame, b: pd.DataFrame) -> None:
    """Same rows and outcomes; numbers to 1e-8. Bit-equality is not promised across processes: arrays that
    arrive by pickle can be aligned differently, and SIMD reductions then round differently, which can move a
    borderline run from one convergence test to the other (both 'converged') or by one iteration."""
    exact = [
        c
        for c in a.columns
        if a[c].dtype == bool
        or c
        in (
            "arm",
            "robot",
            "level",
            "n_poses",
            "seed",
            "data_seed",
            "label",
            "method",
            "variant",
            "outcome",
            "minimum",
            "error",
        )
    ]
    pd.testing.assert_frame_equal(a[exact], b[exact])
    assert ((a.iterations - b.iterations).abs() <= 1).all()
    num = [c for c in a.columns if a[c].dtype == float and c not in TIMING]
    pd.testing.assert_frame_equal(a[num], b[num], check_exact=False, rtol=1e-8, atol=1e-9)


def _add(x, shared):
    return x + shared["k"]


@pytest.mark.parametrize("jobs", [1, 2])
def test_shared_data_reach_every_task(jobs):
    got = {d.index: d.value for d in executor.run_unordered(_add, range(4), jobs=jobs, shared={"k": 10})}
    assert got == {0: 10, 1: 11, 2: 12, 3: 13}


def test_shared_data_are_scattered_once_on_dask(dask_cluster):
    got = {
        d.index: d.value
        for d in executor.run_unordered(_add, range(5), scheduler=dask_cluster.scheduler_address, shared={"k": 1})
    }
    assert got == {i: i + 1 for i in range(5)}
