"""Data for the README's URDF worked example: a perturbed UR5 "measured" at random poses.

Copies example-robot-data's ``ur5_robot.urdf`` into OUT, makes a "true" robot by moving
every joint origin by U(±2 mm) and turning it by U(±0.3°) about x, y, z, puts it in a
measurement frame offset by (3, −2, 1.5) mm and (0.4, −0.2, 0.5)°, and writes
``calibration.csv`` (60 poses) and ``validation.csv`` (30 poses): joint values in degrees,
tool positions in mm with N(0, 0.01 mm) noise. The tool point is (20, −10, 120) mm in
``tool0``. The true robot's FK is casadical's own import of the perturbed URDF (it agrees
with Pinocchio to 1e-12 mm, tests/test_urdf.py). Seeded: the same files every run.

    python3 scripts/urdf_example.py --out build/ur5
    python3 scripts/urdf_example.py --out build/ur5 --check build/ur5/ur5_calibrated.urdf

``--check`` compares the forward kinematics of a calibrated URDF (root ``measurement_frame`` to
``calibrated_tool``) with the true robot on 1000 fresh random poses (seed 1) and prints the
position error, next to that of the nominal URDF.
"""

from __future__ import annotations

import argparse
import shutil
import sysconfig
from pathlib import Path

import numpy as np

from casadical.data import Measurements, write_measurements
from casadical.kinematics import Kinematics
from casadical.modelbuild import matrix_to_rpy, origin_matrix, rpy_matrix
from casadical.urdf import find_chain, import_urdf, read_urdf

TOOL = (20.0, -10.0, 120.0)
BASE_XYZ, BASE_RPY_DEG = (3.0, -2.0, 1.5), (0.4, -0.2, 0.5)


def ur5_urdf() -> Path:
    for key in ("purelib", "platlib"):
        p = Path(sysconfig.get_paths()[key]) / "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf"
        if (p / "ur5_robot.urdf").exists():
            return p / "ur5_robot.urdf"
    raise SystemExit("example-robot-data is not installed: pip install -e '.[test]' (or example-robot-data==6.0.0)")


def perturb(src: Path, dst: Path, rng: np.random.Generator) -> None:
    """Write ``src`` with every moving joint's origin moved ±2 mm and turned ±0.3°."""
    robot = read_urdf(src)
    data = src.read_bytes()
    patches = []
    for j in find_chain(robot, "base_link", "tool0"):
        if j.type == "fixed":
            continue
        T = origin_matrix(j.xyz * 1000 + rng.uniform(-2, 2, 3), j.rpy) @ rpy_matrix(
            np.radians(rng.uniform(-0.3, 0.3, 3))
        )
        org = j.node.find("origin")
        end = data.index(b">", org.start) + 1
        xyz = " ".join(repr(float(v)) for v in T[:3, 3] / 1000)
        rpy = " ".join(repr(float(v)) for v in matrix_to_rpy(T))
        patches.append((org.start, end, f'<origin xyz="{xyz}" rpy="{rpy}"/>'.encode()))
    out, pos = bytearray(), 0
    for s, e, rep in sorted(patches):
        out += data[pos:s] + rep
        pos = e
    dst.write_bytes(bytes(out + data[pos:]))


def _truth(out: Path):
    true = import_urdf(out / "ur5_true.urdf", "base_link", "tool0", TOOL, "full", "pose").model
    eta = true.eta_nominal.copy()  # base block: the measurement frame offset
    eta[:6] = list(BASE_XYZ) + list(np.radians(BASE_RPY_DEG[::-1]))  # tx ty tz, rz(yaw) ry(pitch) rx(roll)
    return true, eta


def check(out: Path, calibrated: Path) -> None:
    """Position error of ``calibrated`` and of the nominal URDF against the truth on fresh poses."""
    true, eta = _truth(out)
    q = np.random.default_rng(1).uniform(-np.pi, np.pi, (1000, 6))
    p_true = Kinematics(true).positions(eta, q)
    cal = import_urdf(calibrated, "measurement_frame", "calibrated_tool", (0, 0, 0), "joint-offsets").model
    nom = import_urdf(out / "ur5_robot.urdf", "base_link", "tool0", TOOL, "joint-offsets").model
    for name, m in (("nominal URDF", nom), (str(calibrated), cal)):
        e = np.linalg.norm(Kinematics(m).positions(m.eta_nominal, q) - p_true, axis=1)
        print(f"{name}: position error on 1000 fresh poses: mean {e.mean():.4f} mm, max {e.max():.4f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="build/ur5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.01, help="σ of the position noise, mm")
    ap.add_argument("--check", metavar="CALIBRATED.urdf", help="compare a calibrated URDF with the truth")
    args = ap.parse_args()
    out = Path(args.out)
    if args.check:
        check(out, Path(args.check))
        return
    out.mkdir(parents=True, exist_ok=True)
    src = ur5_urdf()
    shutil.copyfile(src, out / "ur5_robot.urdf")
    rng = np.random.default_rng(args.seed)
    perturb(src, out / "ur5_true.urdf", rng)
    true, eta = _truth(out)
    kin = Kinematics(true)
    for name, M in (("calibration", 60), ("validation", 30)):
        q = rng.uniform(-180.0, 180.0, (M, 6))
        p = kin.positions(eta, np.radians(q)) + rng.normal(0.0, args.noise, (M, 3))
        write_measurements(Measurements(q, p, None), out / f"{name}.csv")
    print(
        f"wrote {out}/ur5_robot.urdf (nominal), ur5_true.urdf (perturbed), calibration.csv (60 poses), "
        f"validation.csv (30 poses); noise σ = {args.noise} mm"
    )


if __name__ == "__main__":
    main()
