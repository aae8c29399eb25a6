"""Robot sweep: 16 arms of example-robot-data calibrated through the engineer's path, against Pinocchio truth.

For each robot (URDF, base link, tip link, tool point):

1. a "true" robot: every moving joint's origin of the chain moved by U(±2 mm) and turned by U(±0.3°) about
   x, y, z (seeded), placed in a measurement frame offset by a few mm and tenths of a degree;
2. measurements made by **Pinocchio** on the true URDF (not by casadical): 80 calibration poses with
   N(0, 0.01 mm) noise per axis, 500 fresh noiseless poses, joint values uniform within the URDF's limits;
3. the commands a user runs, as subprocesses: ``import-urdf`` (nominal URDF), ``calibrate``, ``fk`` of the
   calibrated ``model.txt`` on the fresh poses, ``export-urdf`` (with the base joint when the URDF allows it,
   else ``--no-base``);
4. the exported URDF evaluated by Pinocchio on the fresh poses: absolute error (exports with a base joint:
   from ``measurement_frame``), and the error after the best rigid registration of the exported chain onto
   the truth (every export; what the chain itself got right, whatever the placement).

Writes ``results/robot_sweep.csv`` and ``results/robot_sweep.md`` (OUT with ``--out``); ``--robots`` runs a
subset (names as in the table). Needs the test extra (``pin``, ``example-robot-data``). About 5 minutes on 2
cores with an empty kernel cache.

    python3 scripts/robot_sweep.py
    python3 scripts/robot_sweep.py --robots ur5 icub-right-arm --out /tmp/sweep
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import sysconfig
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from casadical.modelbuild import matrix_to_rpy, origin_matrix, rpy_matrix
from casadical.outputs import OutputSet
from casadical.studies.render import md_table
from casadical.urdf import find_chain, read_urdf

SEED = 0
NOISE_MM = 0.01
M_CAL, M_FRESH = 80, 500
MEAS_XYZ_MM, MEAS_RPY_DEG = (3.0, -2.0, 1.5), (0.4, -0.2, 0.5)


@dataclass(frozen=True)
class Robot:
    name: str
    urdf: str  # below example-robot-data's robots/ folder
    base: str
    tip: str
    tool: tuple[float, float, float] = (20.0, -10.0, 120.0)


ROBOTS = (
    Robot("ur3", "ur_description/urdf/ur3_robot.urdf", "base_link", "tool0"),
    Robot("ur5", "ur_description/urdf/ur5_robot.urdf", "base_link", "tool0"),
    Robot("ur10", "ur_description/urdf/ur10_robot.urdf", "base_link", "tool0"),
    Robot("panda", "panda_description/urdf/panda.urdf", "panda_link0", "panda_link8"),
    Robot("xarm7", "xarm_description/urdf/xarm7.urdf", "link_base", "link_eef"),
    Robot("kinova-gen2", "kinova_description/robots/kinova.urdf", "j2s6s200_link_base", "j2s6s200_end_effector"),
    Robot("z1", "z1_description/urdf/z1.urdf", "link00", "link06"),
    Robot("so100", "so_arm_description/urdf/so100.urdf", "base", "gripper"),
    Robot("baxter-left-arm", "baxter_description/urdf/baxter.urdf", "left_arm_mount", "left_hand_link"),
    Robot("pr2-right-arm", "pr2_description/urdf/pr2.urdf", "torso_lift_link", "r_gripper_palm_link"),
    Robot("icub-right-arm", "icub_description/robots/icub_reduced.urdf", "chest", "r_hand"),
    Robot("talos-left-arm", "talos_data/robots/talos_reduced.urdf", "torso_2_link", "arm_left_7_link"),
    Robot("tiago-pro-left-arm", "tiago_pro_description/robots/tiago_pro.urdf", "torso_lift_link", "arm_left_tool_link"),
    Robot("romeo-left-arm", "romeo_description/urdf/romeo.urdf", "torso", "l_wrist"),
    Robot("centauro-arm1", "centauro_description/urdf/centauro.urdf", "torso_2", "arm1_6"),
    Robot("ur5-joint-limited", "ur_description/urdf/ur5_joint_limited_robot.urdf", "base_link", "tool0"),
)


def robots_dir() -> Path:
    for key in ("purelib", "platlib"):
        p = Path(sysconfig.get_paths()[key]) / "cmeel.prefix/share/example-robot-data/robots"
        if p.is_dir():
            return p
    raise SystemExit("example-robot-data is not installed: pip install -e '.[test]'")


def perturb(src: Path, dst: Path, robot: Robot, rng: np.random.Generator) -> None:
    """Write ``src`` with every moving joint of the base→tip chain moved ±2 mm and turned ±0.3°."""
    urdf = read_urdf(src)
    data = src.read_bytes()
    patches = []
    for j in find_chain(urdf, robot.base, robot.tip):
        if j.type == "fixed":
            continue
        T = origin_matrix(j.xyz * 1000 + rng.uniform(-2, 2, 3), j.rpy) @ rpy_matrix(
            np.radians(rng.uniform(-0.3, 0.3, 3))
        )
        xyz = " ".join(repr(float(v)) for v in T[:3, 3] / 1000)
        rpy = " ".join(repr(float(v)) for v in matrix_to_rpy(T))
        org = j.node.find("origin")
        if org is not None:
            end = data.index(b">", org.start) + 1
            patches.append((org.start, end, f'<origin xyz="{xyz}" rpy="{rpy}"/>'.encode()))
        else:
            end = data.index(b">", j.node.start) + 1
            patches.append((end, end, f'<origin xyz="{xyz}" rpy="{rpy}"/>'.encode()))
    out, pos = bytearray(), 0
    for s, e, rep in sorted(patches):
        out += data[pos:s] + rep
        pos = e
    dst.write_bytes(bytes(out + data[pos:]))


class PinFK:
    """Pinocchio forward kinematics of one URDF from frame ``a`` to a point in frame ``b`` (mm)."""

    def __init__(self, urdf: Path, joints: list[str]):
        import pinocchio as pin

        self.pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.data = self.model.createData()
        self.joints = [self.model.joints[self.model.getJointId(n)] for n in joints]
        self.prismatic = {n for n, j in read_urdf(urdf).joints.items() if j.type == "prismatic"}
        self.names = joints

    def limits(self) -> np.ndarray:
        """(n, 2) joint ranges in internal units (rad, mm); continuous or unlimited joints: ±π."""
        out = []
        for n, j in zip(self.names, self.joints):
            lo, hi = (self.model.lowerPositionLimit[j.idx_q], self.model.upperPositionLimit[j.idx_q])
            if j.nq == 2 or not (np.isfinite(lo) and np.isfinite(hi)) or hi - lo > 2 * math.pi or hi <= lo:
                lo, hi = -math.pi, math.pi
            scale = 1000.0 if n in self.prismatic else 1.0
            out.append((lo * scale, hi * scale))
        return np.array(out)

    def points(self, Q: np.ndarray, a: str, b: str, tool_mm) -> np.ndarray:
        pin = self.pin
        fa, fb = (self.model.getFrameId(n, pin.FrameType.BODY) for n in (a, b))  # links (a joint may share the name)
        out = np.empty((len(Q), 3))
        for k, qrow in enumerate(Q):
            q = pin.neutral(self.model)
            for n, j, v in zip(self.names, self.joints, qrow):
                if j.nq == 2:
                    q[j.idx_q], q[j.idx_q + 1] = math.cos(v), math.sin(v)
                else:
                    q[j.idx_q] = v / 1000.0 if n in self.prismatic else v
            pin.framesForwardKinematics(self.model, self.data, q)
            X = self.data.oMf[fa].inverse() * self.data.oMf[fb]
            out[k] = X.rotation @ (np.asarray(tool_mm) / 1000.0) * 1000.0 + X.translation * 1000.0
        return out


def registered_error(P: np.ndarray, P_true: np.ndarray) -> np.ndarray:
    """Per-point error after the best rigid transform of P onto P_true (Kabsch)."""
    cp, ct = P.mean(0), P_true.mean(0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (P_true - ct))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return np.linalg.norm((P - cp) @ R.T + ct - P_true, axis=1)


def _csv(path: Path, Q_internal: np.ndarray, kinds: list[bool], P: np.ndarray | None) -> None:
    q = np.array([np.degrees(c) if rev else c for c, rev in zip(Q_internal.T, kinds)]).T
    df = pd.DataFrame(q, columns=[f"q{i + 1}" for i in range(q.shape[1])])
    df.insert(0, "pose", np.arange(1, len(df) + 1))
    if P is not None:
        df[["x", "y", "z"]] = P
    df.to_csv(path, index=False, float_format="%.12g")


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, "-m", "casadical", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=900
    )


def _last_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in (proc.stderr or proc.stdout).strip().splitlines() if ln.strip()]
    return lines[-1][:300] if lines else f"exit {proc.returncode}"


def sweep_one(robot: Robot, root: Path, work: Path, rng: np.random.Generator) -> dict:
    """Calibrate one robot through the CLI against Pinocchio truth; one row of the table."""
    src = root / robot.urdf
    (work / "nominal.urdf").write_bytes(src.read_bytes())
    perturb(src, work / "true.urdf", robot, rng)
    joints = [j.name for j in find_chain(read_urdf(src), robot.base, robot.tip) if j.type != "fixed"]
    kinds = [read_urdf(src).joints[n].type != "prismatic" for n in joints]
    true = PinFK(work / "true.urdf", joints)
    lim = true.limits()
    T_meas = origin_matrix(MEAS_XYZ_MM, np.radians(MEAS_RPY_DEG))

    def measured(Q):
        P = true.points(Q, robot.base, robot.tip, robot.tool)
        return P @ T_meas[:3, :3].T + T_meas[:3, 3]

    Qc = rng.uniform(lim[:, 0], lim[:, 1], (M_CAL, len(joints)))
    Qf = rng.uniform(lim[:, 0], lim[:, 1], (M_FRESH, len(joints)))
    Pf = measured(Qf)
    _csv(work / "calibration.csv", Qc, kinds, measured(Qc) + rng.normal(0.0, NOISE_MM, (M_CAL, 3)))
    _csv(work / "fresh.csv", Qf, kinds, Pf)
    row = dict(robot=robot.name, urdf=robot.urdf, base=robot.base, tip=robot.tip, joints=len(joints))
    tool = ",".join(repr(v) for v in robot.tool)
    steps = [
        (
            "import",
            [
                "import-urdf",
                "nominal.urdf",
                "--base",
                robot.base,
                "--tip",
                robot.tip,
                f"--tool={tool}",
                "--out",
                "model.txt",
            ],
        ),
        ("calibrate", ["calibrate", "model.txt", "calibration.csv", "--no-figures", "--out", "cal"]),
        ("fk", ["fk", "cal/model.txt", "fresh.csv", "--out", "fresh_fk.csv"]),
    ]
    outcome = "ok"
    for what, args in steps:
        proc = _run(args, work)
        if proc.returncode != 0 and what == "calibrate":  # keep the failed fit's numbers: what went wrong
            outcome = f"calibrate failed: {_last_line(proc)}"
            _run([*args, "--allow-failure"], work)
            break
        if proc.returncode != 0:
            return {**row, "outcome": f"{what} failed: {_last_line(proc)}"}
    nominal = PinFK(work / "nominal.urdf", joints).points(Qf, robot.base, robot.tip, robot.tool)
    row["nominal_fresh_mean_mm"] = float(registered_error(nominal, Pf).mean())
    if (work / "cal" / "summary.csv").is_file():
        summary = pd.read_csv(work / "cal" / "summary.csv").iloc[0]
        row.update(
            n_identified=int(summary["n_free"]),
            status=summary["status"],
            iterations=int(summary["iterations"]),
            cal_rms_mm=float(summary["cal_rms_mm"]),
        )
    if outcome != "ok":
        return {**row, "outcome": outcome}
    fk = pd.read_csv(work / "fresh_fk.csv")
    row.update(model_fresh_mean_mm=float(fk["error_mm"].mean()), model_fresh_max_mm=float(fk["error_mm"].max()))
    return {**row, **export_check(robot, work, joints, Qf, Pf)}


def export_check(robot: Robot, work: Path, joints: list[str], Qf: np.ndarray, Pf: np.ndarray) -> dict:
    """export-urdf, and the exported URDF against the truth (Pinocchio on the fresh poses).

    With the base joint in the URDF (its root is --base's ancestor through fixed joints only), FK runs from
    ``measurement_frame``; otherwise the placement export-urdf wrote to ``calibrated_base.csv`` is composed with
    FK from --base, as a user would place it (a frames file, or the robot's mounting in the cell).
    """
    proc = _run(
        [
            "export-urdf",
            "model.txt",
            "--params",
            "cal/parameters.csv",
            "--template",
            "nominal.urdf",
            "--out",
            "calibrated.urdf",
        ],
        work,
    )
    if proc.returncode != 0:
        return {"outcome": f"export-urdf failed: {_last_line(proc)}"}
    fk = PinFK(work / "calibrated.urdf", joints)
    placement = work / "calibrated_base.csv"
    with_base = b'name="measurement_frame"' in (work / "calibrated.urdf").read_bytes()
    if with_base:
        P = fk.points(Qf, "measurement_frame", "calibrated_tool", (0.0, 0.0, 0.0))
        export = "base joint in the URDF"
    elif placement.is_file():
        f = pd.read_csv(placement).iloc[0]
        B = origin_matrix([f["x_mm"], f["y_mm"], f["z_mm"]], np.radians([f["roll_deg"], f["pitch_deg"], f["yaw_deg"]]))
        P = fk.points(Qf, robot.base, "calibrated_tool", (0.0, 0.0, 0.0)) @ B[:3, :3].T + B[:3, 3]
        export = "placement file (base below moving joints)"
    else:
        P = fk.points(Qf, robot.base, "calibrated_tool", (0.0, 0.0, 0.0))
        export = "no placement written"
    err = np.linalg.norm(P - Pf, axis=1).mean()
    return {
        "export": export,
        "urdf_fresh_mean_mm": float(err),
        "urdf_registered_mean_mm": float(registered_error(P, Pf).mean()),
        "outcome": "ok" if err < 10 * NOISE_MM else "exported URDF misses the calibrated model",
    }


COLUMNS = [
    "robot",
    "joints",
    "n_identified",
    "status",
    "iterations",
    "cal_rms_mm",
    "nominal_fresh_mean_mm",
    "model_fresh_mean_mm",
    "model_fresh_max_mm",
    "export",
    "urdf_fresh_mean_mm",
    "urdf_registered_mean_mm",
    "outcome",
    "urdf",
    "base",
    "tip",
]


def render(df: pd.DataFrame) -> str:
    """results/robot_sweep.md: the table and what it shows."""
    floor = NOISE_MM * math.sqrt(3)
    ok = df[df["outcome"] == "ok"]
    lines = [
        "# Robot sweep: example-robot-data arms against Pinocchio truth",
        "",
        f"Written by `scripts/robot_sweep.py` (seed {SEED}). Per robot: a true robot with every joint origin "
        "moved by up to ±2 mm and ±0.3°, in an offset measurement frame; Pinocchio measures "
        f"{M_CAL} calibration poses (noise σ = {NOISE_MM} mm per axis) and {M_FRESH} fresh noiseless poses "
        "within the URDF's joint limits. casadical runs as a user runs it: import-urdf, calibrate, fk, "
        "export-urdf.",
        "",
        "- `nominal_fresh_mean_mm`: the nominal URDF on the fresh poses, after the best rigid registration "
        "(what the chain gets wrong before calibration, whatever the placement);",
        "- `model_fresh_mean_mm`: the calibrated `model.txt` on the fresh poses (absolute, in the measurement "
        f"frame). The noise floor of a point is σ√3 ≈ {floor:.3f} mm; an estimate's error is far below it;",
        "- `urdf_fresh_mean_mm`: the exported URDF evaluated by Pinocchio, absolute: from `measurement_frame` "
        "when the base joint is in the URDF, else the placement export-urdf writes to `OUT_base.csv` composed "
        "with FK from the base link;",
        "- `urdf_registered_mean_mm`: the exported URDF after the best rigid registration onto the truth.",
        "",
        f"{len(ok)} of {len(df)} robots go through the whole path: the exported URDF (with its placement) "
        f"reproduces the truth within {10 * NOISE_MM:g} mm on fresh poses.",
        "",
        md_table(df, [c for c in COLUMNS if c not in ("urdf", "base", "tip")]),
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results", help="output folder (default: results)")
    ap.add_argument("--robots", nargs="+", metavar="NAME", help=f"a subset of: {' '.join(r.name for r in ROBOTS)}")
    args = ap.parse_args()
    chosen = [r for r in ROBOTS if not args.robots or r.name in args.robots]
    unknown = set(args.robots or ()) - {r.name for r in ROBOTS}
    if unknown:
        ap.error(f"unknown robots {sorted(unknown)}; choose from {[r.name for r in ROBOTS]}")
    root = robots_dir()
    rows = []
    with tempfile.TemporaryDirectory(prefix="casadical-sweep-") as tmp:
        for k, robot in enumerate(chosen):
            rng = np.random.default_rng([SEED, k])
            work = Path(tmp) / robot.name
            work.mkdir()
            row = sweep_one(robot, root, work, rng)
            print(
                f"{robot.name}: {row.get('outcome')}; calibrated model {row.get('model_fresh_mean_mm', float('nan')):.4f} mm, "
                f"URDF {row.get('urdf_fresh_mean_mm', float('nan')):.4f} mm",
                file=sys.stderr,
            )
            rows.append(row)
    df = pd.DataFrame(rows).reindex(columns=COLUMNS)
    with OutputSet(args.out, "robot_sweep", adopt=True) as out:
        out.write_csv("robot_sweep.csv", df, index=False, float_format="%.6g")
        out.write_text("robot_sweep.md", render(df))
    print(Path(args.out) / "robot_sweep.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main())
