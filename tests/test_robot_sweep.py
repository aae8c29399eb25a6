"""scripts/robot_sweep.py on two named robots: the engineer's path against Pinocchio truth.

The UR5 (base link = URDF root) and the Talos left arm (base link below moving torso joints): measurements
by Pinocchio on a perturbed URDF, then import-urdf, calibrate, fk and export-urdf as subprocesses.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

REPO = Path(__file__).resolve().parents[1]
pytest.importorskip("pinocchio", reason="pin (Pinocchio, test extra) not installed")


@pytest.fixture(scope="module")
def sweep(tmp_path_factory) -> pd.DataFrame:
    out = tmp_path_factory.mktemp("sweep")
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "scripts" / "robot_sweep.py"),
            "--robots",
            "ur5",
            "talos-left-arm",
            "--out",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "robot_sweep.md").is_file()
    return pd.read_csv(out / "robot_sweep.csv").set_index("robot")


@pytest.mark.parametrize("robot", ["ur5", "talos-left-arm"])
def test_calibrated_model_reaches_the_noise_floor_on_fresh_poses(sweep, robot):
    r = sweep.loc[robot]
    assert r["status"].startswith("converged"), r["status"]
    assert r["nominal_fresh_mean_mm"] > 1.0  # the perturbation is seen before calibration
    assert r["model_fresh_mean_mm"] < 0.01  # 0.01 mm noise per axis on 80 poses
    assert 0.008 < r["cal_rms_mm"] < 0.03  # a fit at the noise level, not below it


@pytest.mark.parametrize("robot", ["ur5", "talos-left-arm"])
def test_exported_urdf_keeps_the_calibrated_chain(sweep, robot):
    r = sweep.loc[robot]
    assert r["urdf_registered_mean_mm"] < 0.01  # Pinocchio on the exported URDF, after registration
    assert r["urdf_fresh_mean_mm"] < 0.01  # and with the placement export-urdf wrote
    assert r["outcome"] == "ok"


def test_placement_goes_where_the_urdf_can_hold_it(sweep):
    assert sweep.loc["ur5", "export"] == "base joint in the URDF"  # base_link is the root
    assert sweep.loc["talos-left-arm", "export"].startswith("placement file")  # torso joints above the base
