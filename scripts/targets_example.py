"""The example data of docs/setups/targets.md: three SMRs on a Panda's flange, measured by Pinocchio.

A perturbed example-robot-data Panda (scripts/robot_sweep.py's perturbation and measurement frame), three
SMRs about 100 mm apart on ``panda_link8``, N(0, 0.01 mm) noise per axis. Writes to problems/setups/:

* ``targets_model.txt``: ``import-urdf`` of the nominal Panda with ``--tool`` once per SMR (tool1..tool3);
* ``targets_wide.csv``: 30 calibration poses in the wide form ``x1,y1,z1,x2,y2,z2,x3,y3,z3``, with the
  second SMR hidden (empty cells) in every fifth pose;
* ``targets_long.csv``: 12 validation poses in the long form ``pose, target, q1..q7, x, y, z``.

Needs the test extra (``pin``, ``example-robot-data``)::

    python3 scripts/targets_example.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import robot_sweep as rs  # noqa: E402  (the perturbation, Pinocchio FK and measurement frame)

SMRS = ((60.0, 0.0, 80.0), (-30.0, 52.0, 80.0), (-30.0, -52.0, 80.0))
OUT = REPO / "problems" / "setups"


def main() -> None:
    from casadical.modelbuild import origin_matrix
    from casadical.urdf import find_chain, read_urdf

    robot = next(r for r in rs.ROBOTS if r.name == "panda")
    src = rs.robots_dir() / robot.urdf
    rng = np.random.default_rng(27)
    OUT.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        true_urdf = Path(tmp) / "true.urdf"
        rs.perturb(src, true_urdf, robot, rng)
        joints = [j.name for j in find_chain(read_urdf(src), robot.base, robot.tip) if j.type != "fixed"]
        true = rs.PinFK(true_urdf, joints)
    lim = true.limits()
    T = origin_matrix(rs.MEAS_XYZ_MM, np.radians(rs.MEAS_RPY_DEG))

    def measured(Q):
        P = [true.points(Q, robot.base, robot.tip, s) @ T[:3, :3].T + T[:3, 3] for s in SMRS]
        return np.stack(P, axis=1) + rng.normal(0.0, rs.NOISE_MM, (len(Q), len(SMRS), 3))

    tools = [f"--tool={','.join(repr(v) for v in s)}" for s in SMRS]
    subprocess.run(
        [sys.executable, "-m", "casadical", "import-urdf", str(src), "--base", robot.base, "--tip", robot.tip]
        + tools
        + ["--out", str(OUT / "targets_model.txt")],
        check=True,
        capture_output=True,
    )
    text = (OUT / "targets_model.txt").read_text().replace(str(src), robot.urdf)
    (OUT / "targets_model.txt").write_text(text)
    qcols = [f"q{i + 1}" for i in range(len(joints))]
    Qc = rng.uniform(lim[:, 0], lim[:, 1], (30, len(joints)))
    Pc = measured(Qc)
    Pc[::5, 1] = np.nan  # SMR 2 hidden from the tracker in every fifth pose: empty cells
    wide = pd.DataFrame(np.degrees(Qc), columns=qcols)
    wide.insert(0, "pose", np.arange(1, len(Qc) + 1))
    for k in range(len(SMRS)):
        wide[[f"x{k + 1}", f"y{k + 1}", f"z{k + 1}"]] = Pc[:, k]
    wide.to_csv(OUT / "targets_wide.csv", index=False, float_format="%.6f")
    Qv = rng.uniform(lim[:, 0], lim[:, 1], (12, len(joints)))
    Pv = measured(Qv)
    rows = [
        {"pose": m + 1, "target": k + 1, **dict(zip(qcols, np.degrees(Qv[m]))), **dict(zip("xyz", Pv[m, k]))}
        for m in range(len(Qv))
        for k in range(len(SMRS))
    ]
    pd.DataFrame(rows).to_csv(OUT / "targets_long.csv", index=False, float_format="%.6f")
    print(f"wrote {OUT}/targets_model.txt, targets_wide.csv, targets_long.csv")


if __name__ == "__main__":
    main()
