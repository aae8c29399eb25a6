"""Setup study: fresh-pose accuracy per measurement setup against the number of poses, Pinocchio truth.

For a 6R robot (UR5) and a 7R robot (Panda) of example-robot-data:

1. a "true" robot as in ``scripts/robot_sweep.py``: every moving joint's origin moved by U(±2 mm) and turned
   by U(±0.3°), in a measurement frame offset by a few mm and tenths of a degree;
2. measurements made by **Pinocchio** on the true URDF (not by casadical), noise σ = 0.01 mm per axis on
   measured points, the tip's offset inside a socket, the offset along a plane's normal:

   - ``1 SMR``, ``2 SMRs``, ``3 SMRs``: tool points about 100 mm apart, positions only (wide columns
     ``x1,y1,z1,…``);
   - ``pose``: one tool point with its frame's rotation (``r11..r33``, σ_rot = 0.001°);
   - ``socket``: the tip in one fixed socket (joint readings only: configurations by inverse kinematics of
     the TRUE robot); ``2 sockets + distance``: two sockets 50 mm apart with ``--distance A,B,50``;
   - ``plane``: the tip on one plane (``plane`` column);

3. the commands a user runs, as subprocesses: ``import-urdf`` (nominal URDF, one ``--tool`` per target),
   ``calibrate --method varpro``; the calibrated model evaluated on 300 fresh poses.

Fresh-pose accuracy is the mean error of tool point 1 after the best rigid registration onto the truth
(``registered``: what the chain got right whatever the placement; instrument-free setups cannot place the
robot) and, where the setup fixes the measurement frame, the absolute error. The poses column counts
configurations (per socket for the socket setups).

Writes ``results/setup_study.csv`` and ``results/setup_study.md`` (OUT with ``--out``). Needs the test extra
(``pin``, ``example-robot-data``). ``--quick`` runs one robot and two pose counts.

    python3 scripts/setup_study.py
    python3 scripts/setup_study.py --quick --out /tmp/study
    python3 scripts/setup_study.py --check      # rerun and compare with results/ (the reproducibility contract)
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robot_sweep import MEAS_RPY_DEG, MEAS_XYZ_MM, ROBOTS, PinFK, _run, perturb, registered_error, robots_dir  # noqa: E402

from casadical.kinematics import Kinematics  # noqa: E402
from casadical.model import load_model  # noqa: E402
from casadical.modelbuild import origin_matrix  # noqa: E402
from casadical.outputs import OutputSet  # noqa: E402
from casadical.studies.render import md_table  # noqa: E402
from casadical.urdf import find_chain, read_urdf  # noqa: E402

SEED = 0
NOISE_MM = 0.01
NOISE_ROT_DEG = 0.001
M_FRESH = 300
POSES = (20, 40, 80)
#: tool points (mm, last frame), about 100 mm apart
TOOLS = ((20.0, -10.0, 120.0), (120.0, -10.0, 120.0), (20.0, 90.0, 120.0))
SOCKET_DISTANCE_MM = 50.0


@dataclass(frozen=True)
class Setup:
    name: str
    targets: int = 1  # tool points measured (SMR setups)
    kind: str = "points"  # points | pose | socket | sockets | plane


SETUPS = (
    Setup("1 SMR"),
    Setup("2 SMRs", 2),
    Setup("3 SMRs", 3),
    Setup("pose", 1, "pose"),
    Setup("socket", 1, "socket"),
    Setup("2 sockets + distance", 1, "sockets"),
    Setup("plane", 1, "plane"),
)


class Truth:
    """The true robot (Pinocchio) in the measurement frame: points, frames, and inverse kinematics."""

    def __init__(self, urdf: Path, joints: list[str], base: str, tip: str, rng: np.random.Generator):
        self.fk = PinFK(urdf, joints)
        self.base, self.tip, self.rng = base, tip, rng
        self.lim = self.fk.limits()
        self.T = origin_matrix(MEAS_XYZ_MM, np.radians(MEAS_RPY_DEG))

    def random_q(self, n: int) -> np.ndarray:
        return self.rng.uniform(self.lim[:, 0], self.lim[:, 1], (n, len(self.lim)))

    def points(self, Q: np.ndarray, tool=TOOLS[0]) -> np.ndarray:
        P = self.fk.points(Q, self.base, self.tip, tool)
        return P @ self.T[:3, :3].T + self.T[:3, 3]

    def rotations(self, Q: np.ndarray) -> np.ndarray:
        """Tool frame rotations in the measurement frame, from three points of the frame."""
        o = self.points(Q, (0.0, 0.0, 0.0))
        axes = [self.points(Q, tuple(1000.0 * np.eye(3)[k])) - o for k in range(3)]
        R = np.stack([a / 1000.0 for a in axes], axis=2)
        U, _, Vt = np.linalg.svd(R)
        return U @ Vt

    def solve(self, q0: np.ndarray, f, tol: float = 1e-9) -> np.ndarray | None:
        """Newton with the minimum-norm step on f(q) = 0 (finite-difference Jacobian); None if it fails."""
        q = q0.copy()
        for _ in range(30):
            e = np.atleast_1d(f(q[None])[0])
            if np.abs(e).max() < tol:
                inside = np.all((q >= self.lim[:, 0]) & (q <= self.lim[:, 1]))
                return q if inside else None
            h = 1e-7
            Qh = q + h * np.eye(len(q))
            J = (f(Qh).reshape(len(q), -1) - e) / h  # (n, k): row j = ∂f/∂q_j
            q = q - np.linalg.lstsq(J.T, e, rcond=None)[0]
        return None

    def configurations(self, n: int, f) -> np.ndarray:
        """``n`` in-range configurations with f(q) = 0 from random starts."""
        out: list[np.ndarray] = []
        for _ in range(200 * n):
            q = self.solve(self.random_q(1)[0], f)
            if q is not None:
                out.append(q)
                if len(out) == n:
                    break
        if len(out) < n:
            raise RuntimeError(f"inverse kinematics found {len(out)} of {n} configurations")
        return np.array(out)


def similarity_error(P: np.ndarray, P_true: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-point error after the best similarity transform (rotation, translation and scale; Umeyama) of P
    onto P_true, and the scale: what the chain got right up to its overall size."""
    cp, ct = P.mean(0), P_true.mean(0)
    A, B = P - cp, P_true - ct
    U, S, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    c = float(np.sum(S * np.diag(D)) / np.sum(A * A))
    return np.linalg.norm(c * A @ R.T + ct - P_true, axis=1), c


def _q_columns(Q: np.ndarray, kinds: list[bool]) -> pd.DataFrame:
    q = np.array([np.degrees(c) if rev else c for c, rev in zip(Q.T, kinds)]).T
    return pd.DataFrame(q, columns=[f"q{i + 1}" for i in range(q.shape[1])])


def measurements(setup: Setup, truth: Truth, n: int, kinds: list[bool]) -> tuple[pd.DataFrame, list[str]]:
    """The data file of one setup with ``n`` configurations (per socket) and the extra calibrate flags."""
    rng = truth.rng
    if setup.kind in ("points", "pose"):
        Q = truth.random_q(n)
        df = _q_columns(Q, kinds)
        if setup.targets == 1:
            df[["x", "y", "z"]] = truth.points(Q) + rng.normal(0.0, NOISE_MM, (n, 3))
        for k in range(setup.targets if setup.targets > 1 else 0):
            df[[f"x{k + 1}", f"y{k + 1}", f"z{k + 1}"]] = truth.points(Q, TOOLS[k]) + rng.normal(0.0, NOISE_MM, (n, 3))
        flags = ["--sigma-pos", str(NOISE_MM)]
        if setup.kind == "pose":
            R = truth.rotations(Q)
            noise = np.radians(NOISE_ROT_DEG) * rng.normal(size=(n, 3))
            R = np.einsum("mij,mjk->mik", R, np.stack([_rodrigues(v) for v in noise]))
            for i in range(3):
                for j in range(3):
                    df[f"r{i + 1}{j + 1}"] = R[:, i, j]
            flags += ["--sigma-rot", str(NOISE_ROT_DEG)]
        return df, flags
    if setup.kind in ("socket", "sockets"):
        s_a = truth.points(truth.random_q(1))[0]
        sockets = {"A": s_a}
        flags = ["--sigma-pos", str(NOISE_MM)]
        if setup.kind == "sockets":  # B 50 mm from A in a direction the robot reaches
            for _ in range(20):
                u = rng.normal(size=3)
                s_b = s_a + SOCKET_DISTANCE_MM * u / np.linalg.norm(u)
                if truth.solve(truth.random_q(1)[0], lambda Qx, t=s_b: truth.points(Qx) - t) is not None:
                    break
            sockets["B"] = s_b
            flags += ["--distance", f"A,B,{SOCKET_DISTANCE_MM:g}"]
        frames = []
        for label, s in sockets.items():
            tips = s + rng.normal(0.0, NOISE_MM, (n, 3))  # the tip's offset inside the socket
            Q = np.array([truth.configurations(1, lambda Qx, t=t: truth.points(Qx) - t)[0] for t in tips])
            d = _q_columns(Q, kinds)
            d["point"] = label
            frames.append(d)
        return pd.concat(frames, ignore_index=True), flags
    # plane: normal tilted from the measurement z axis, through a reachable point
    p0 = truth.points(truth.random_q(1))[0]
    nrm = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    offs = rng.normal(0.0, NOISE_MM, n)
    Q = np.array([truth.configurations(1, lambda Qx, o=o: (truth.points(Qx) - p0) @ nrm - o)[0] for o in offs])
    df = _q_columns(Q, kinds)
    df["plane"] = "P"
    return df, ["--sigma-pos", str(NOISE_MM)]


def _rodrigues(v: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(v)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / max(th, 1e-300)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def predicted(model_path: Path, Q: np.ndarray) -> np.ndarray:
    """Tool point 1 of a calibrated model file at joint values Q (internal units), mm."""
    m = load_model(model_path)
    if len(m.tool_groups) > 1:
        m, _ = m.single_tool(m.tool_groups[0])
    return Kinematics(m).positions(m.eta_nominal, Q)


def study_one(robot, root: Path, work: Path, rng: np.random.Generator, poses, progress, setups) -> list[dict]:
    src = root / robot.urdf
    (work / "nominal.urdf").write_bytes(src.read_bytes())
    perturb(src, work / "true.urdf", robot, rng)
    joints = [j.name for j in find_chain(read_urdf(src), robot.base, robot.tip) if j.type != "fixed"]
    kinds = [read_urdf(src).joints[n].type != "prismatic" for n in joints]
    truth = Truth(work / "true.urdf", joints, robot.base, robot.tip, rng)
    Qf = truth.random_q(M_FRESH)
    Pf = truth.points(Qf)
    rows = []
    for setup in setups:
        tools = TOOLS[: setup.targets]
        model = work / f"model_{setup.targets}_{setup.kind}.txt"
        args = ["import-urdf", "nominal.urdf", "--base", robot.base, "--tip", robot.tip, "--out", model.name]
        args += [f"--tool={','.join(repr(v) for v in t)}" for t in tools]
        if setup.kind == "pose":
            args += ["--measure", "pose"]
        proc = _run(args, work)
        if proc.returncode != 0:
            rows.append(dict(robot=robot.name, setup=setup.name, outcome=f"import failed: {proc.stderr[-300:]}"))
            continue
        for n in poses:
            row = dict(robot=robot.name, setup=setup.name, poses=n)
            try:
                df, flags = measurements(setup, truth, n, kinds)
            except RuntimeError as exc:
                rows.append({**row, "outcome": str(exc)})
                continue
            data = work / f"{setup.kind}_{setup.targets}_{n}.csv"
            df.insert(0, "pose", np.arange(1, len(df) + 1))
            df.to_csv(data, index=False, float_format="%.12g")
            out = work / f"cal_{setup.kind}_{setup.targets}_{n}"
            cmd = ["calibrate", model.name, data.name, "--method", "varpro", "--no-figures", "--out", out.name]
            proc = _run(cmd + flags, work)
            row["rows"] = len(df)
            if proc.returncode != 0:
                lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
                why = next((ln for ln in lines if ": error: " in ln), lines[-1] if lines else str(proc.returncode))
                rows.append({**row, "outcome": f"calibrate failed: {why.split(': error: ', 1)[-1][:200]}"})
                progress(f"{robot.name} {setup.name} {n}: {rows[-1]['outcome']}")
                continue
            P = predicted(out / "model.txt", Qf)
            row["registered_mean_mm"] = float(registered_error(P, Pf).mean())
            sim, scale = similarity_error(P, Pf)
            row.update(similar_mean_mm=float(sim.mean()), scale_error=scale - 1.0)
            if setup.kind in ("points", "pose"):
                row["absolute_mean_mm"] = float(np.linalg.norm(P - Pf, axis=1).mean())
            summary = pd.read_csv(out / "summary.csv").iloc[0]
            row.update(n_free=int(summary["n_free"]), cal_rms_mm=float(summary["cal_rms_mm"]), outcome="ok")
            rows.append(row)
            progress(f"{robot.name} {setup.name} {n}: registered {row['registered_mean_mm']:.4f} mm")
    return rows


COLUMNS = [
    "robot",
    "setup",
    "poses",
    "rows",
    "n_free",
    "cal_rms_mm",
    "absolute_mean_mm",
    "registered_mean_mm",
    "similar_mean_mm",
    "scale_error",
    "outcome",
]


def render(df: pd.DataFrame) -> str:
    ok = df[df["outcome"] == "ok"]
    wide = ok.pivot_table(index=["robot", "setup"], columns="poses", values="registered_mean_mm", sort=False)
    wide.columns = [f"{c} poses (mm)" for c in wide.columns]
    wide = wide.reset_index()
    sim = ok.pivot_table(index=["robot", "setup"], columns="poses", values="similar_mean_mm", sort=False)
    sim.columns = [f"{c} poses (mm)" for c in sim.columns]
    sim = sim.reset_index()
    lines = [
        "# Setup study: fresh-pose accuracy per measurement setup",
        "",
        f"Written by `scripts/setup_study.py` (seed {SEED}). True robots as in the robot sweep (joint origins "
        f"moved by up to ±2 mm and ±0.3°); Pinocchio makes the measurements, noise σ = {NOISE_MM} mm per axis "
        f"(sockets: the tip's offset inside the socket; plane: along the normal), σ_rot = {NOISE_ROT_DEG}°. "
        f"casadical runs as a user runs it (import-urdf, calibrate --method varpro). {M_FRESH} fresh poses.",
        "",
        "Registered mean error of tool point 1 on the fresh poses (after the best rigid registration onto the "
        "truth: the instrument-free setups cannot place the robot), by poses (configurations per socket):",
        "",
        md_table(wide, list(wide.columns)),
        "",
        "`n/a`: no fit (the run's `outcome` below: a plane touched in 20 poses gives 20 rows for 20 free "
        "parameters, underdetermined). A single socket or a plane cannot determine the scale: one length is "
        "fixed at its nominal value, and the registered error is mostly that scale error "
        "(`scale_error`: the best similarity transform's scale − 1). After the best similarity transform "
        "(rotation, translation and scale), what the chain got right up to its size:",
        "",
        md_table(sim, list(sim.columns)),
        "",
        "All runs:",
        "",
        md_table(df, [c for c in COLUMNS if c in df.columns]),
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results", help="output folder (default: results)")
    ap.add_argument("--quick", action="store_true", help="UR5 only, 20 and 40 poses")
    ap.add_argument("--setups", nargs="+", metavar="NAME", help=f"a subset of: {'; '.join(s.name for s in SETUPS)}")
    args = ap.parse_args()
    unknown = set(args.setups or ()) - {s.name for s in SETUPS}
    if unknown:
        ap.error(f"unknown setups {sorted(unknown)}")
    chosen = [r for r in ROBOTS if r.name in (("ur5",) if args.quick else ("ur5", "panda"))]
    poses = POSES[:2] if args.quick else POSES
    root = robots_dir()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="casadical-setups-") as tmp:
        for k, robot in enumerate(chosen):
            work = Path(tmp) / robot.name
            work.mkdir()
            chosen_setups = [s for s in SETUPS if not args.setups or s.name in args.setups]
            rng = np.random.default_rng([SEED, k])
            rows += study_one(robot, root, work, rng, poses, lambda s: print(s, file=sys.stderr), chosen_setups)
    df = pd.DataFrame(rows).reindex(columns=COLUMNS)
    df.to_csv(Path(tempfile.gettempdir()) / "setup_study_rows.csv", index=False)  # a copy before rendering
    with OutputSet(args.out, "setup_study", adopt=True) as out:
        out.write_csv("setup_study.csv", df, index=False, float_format="%.6g")
        out.write_text("setup_study.md", render(df))
    print(Path(args.out) / "setup_study.csv")
    return 0


if __name__ == "__main__":
    if "--check" in sys.argv[1:]:  # regenerate into a temporary folder and compare with results/ (check.py)
        from casadical.studies.check import check_script

        sys.exit(check_script(__file__, sys.argv[1:]))
    sys.exit(main())
