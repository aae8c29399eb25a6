"""The example data of docs/setups/contacts.md: a PUMA 560 (problems/puma560) touching sockets and a plane.

A "true" PUMA (the built-in model with every parameter moved by up to ±1 mm / ±0.1°, seed 0) puts its tool
tip into two sockets 50 mm apart, 30 configurations each (by a Newton solve on the true robot from random
starts), with the tip 0.01 mm off the socket's centre per axis (the socket's play); on a plane, 40
configurations with a 0.01 mm offset along the normal; and 20 poses measured by a tracker (0.01 mm per axis).
Writes, in problems/setups/ (or --out):

- ``sockets.csv``: ``pose, q1..q6, point, sigma_pos_mm``;
- ``plane.csv``: ``pose, q1..q6, plane, sigma_pos_mm``;
- ``mixed.csv``: the 20 tracker rows (x, y, z) and the socket rows in one file;
- ``truth.csv``: the true parameters (file units) and the socket locations, for the docs' check.

    python3 scripts/contact_example.py
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from casadical.kinematics import Kinematics
from casadical.problems import puma560

SEED, NOISE_MM, M_SOCKET, M_PLANE, M_TRACKER = 0, 0.01, 30, 40, 20
DISTANCE_MM = 50.0


def true_robot(seed: int = SEED):
    """The built-in PUMA and a true η (internal units) near its nominal values."""
    model = puma560().model
    rng = np.random.default_rng(seed)
    eta = model.eta_nominal.copy()
    eta[model.rot_index] += np.radians(rng.uniform(-0.1, 0.1, model.n_rot))
    eta[model.trans_index] += rng.uniform(-1.0, 1.0, model.n_trans)
    return model, eta


def solve_contact(kin, eta, q0, residual, tol=1e-10, iters=40):
    """Newton (minimum-norm steps, finite-difference Jacobian in q) on the true robot: residual(p) = 0."""
    q = q0.copy()
    for _ in range(iters):
        p = kin.positions(eta, q[None])[0]
        e = residual(p)
        if np.linalg.norm(e) < tol:
            return q
        h = 1e-7
        Pq = kin.positions(eta, q[None] + h * np.eye(len(q)))
        J = np.array([(residual(pk) - e) / h for pk in Pq]).T
        q = q - np.linalg.pinv(np.atleast_2d(J)) @ np.atleast_1d(e)
    return None


def contact_configurations(kin, eta, q_centre, residual, n, rng, spread=1.0):
    out = []
    while len(out) < n:
        q = solve_contact(kin, eta, q_centre + rng.uniform(-spread, spread, len(q_centre)), residual)
        if q is not None and np.all(np.abs(q) < 2 * np.pi):
            out.append(q)
    return np.array(out)


def make(out: Path) -> None:
    model, eta = true_robot()
    kin = Kinematics(model)
    rng = np.random.default_rng(SEED + 1)
    qc = np.radians([20.0, -40.0, 30.0, 10.0, 40.0, 0.0])
    sA = kin.positions(eta, qc[None])[0]
    sB = sA + DISTANCE_MM * np.array([0.6, 0.0, 0.8])
    rows = []
    for label, s in (("A", sA), ("B", sB)):
        for _ in range(M_SOCKET):
            tip = s + rng.normal(0, NOISE_MM, 3)
            q = contact_configurations(kin, eta, qc, lambda p, t=tip: p - t, 1, rng)[0]
            rows.append({"q": q, "point": label})
    n = np.array([0.0, 0.0, 1.0])
    d = float(n @ sA) - 100.0
    plane = []
    for _ in range(M_PLANE):
        off = rng.normal(0, NOISE_MM)
        plane.append(contact_configurations(kin, eta, qc, lambda p, o=off: np.array([n @ p - d - o]), 1, rng, 1.5)[0])
    cols = [f"q{k + 1}" for k in range(model.n_joints)]

    def frame(Q, extra):
        df = pd.DataFrame(np.degrees(Q), columns=cols)
        df.insert(0, "pose", np.arange(1, len(df) + 1))
        for k, v in extra.items():
            df[k] = v
        return df

    sockets = frame(np.array([r["q"] for r in rows]), {"point": [r["point"] for r in rows], "sigma_pos_mm": NOISE_MM})
    out.mkdir(parents=True, exist_ok=True)
    sockets.to_csv(out / "sockets.csv", index=False, float_format="%.9g")
    frame(np.array(plane), {"plane": "table", "sigma_pos_mm": NOISE_MM}).to_csv(
        out / "plane.csv", index=False, float_format="%.9g"
    )
    Qt = np.radians(rng.uniform(-120, 120, (M_TRACKER, model.n_joints)))
    Pt = kin.positions(eta, Qt) + rng.normal(0, NOISE_MM, (M_TRACKER, 3))
    tracker = frame(Qt, {"x": Pt[:, 0], "y": Pt[:, 1], "z": Pt[:, 2], "point": "", "sigma_pos_mm": NOISE_MM})
    sock = sockets.assign(x=np.nan, y=np.nan, z=np.nan)[tracker.columns]
    mixed = pd.concat([tracker, sock.assign(pose=sock["pose"] + M_TRACKER)], ignore_index=True)
    mixed.to_csv(out / "mixed.csv", index=False, float_format="%.9g")
    truth = [{"name": k, "value": v} for k, v in zip(model.names, model.eta_to_file_units(eta))]
    truth += [{"name": f"socket.{lab}.{a}", "value": v} for lab, s in (("A", sA), ("B", sB)) for a, v in zip("xyz", s)]
    pd.DataFrame(truth).to_csv(out / "truth.csv", index=False, float_format="%.12g")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "problems/setups"))
    make(Path(ap.parse_args().out))
