"""Sec. 2.3.2: the number of parameters identifiable from positions, N = 4R + 2P + 3 (eq. 2.11).

Two checks, both by the structural rank of the position Jacobian (the rank
of the column-normalised J at random parameters near nominal, random poses):

* every model in ``problems/`` (its identified-parameter count, the formula
  and the rank), including the synthetic prismatic robot ``problems/rpprr``;
* *complete* parameterisations of random generic chains of revolute (R) and
  prismatic (P) joints — six identified parameters for the base and for every
  joint, three for the tool point — whose rank is the number of independent
  parameters, whatever the chosen parameterisation.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from ..identifiability import structural_rank
from ..kinematics import Kinematics
from ..model import RobotModel, load_model, parse_model
from ..problems import problems_dir
from ..synthetic import random_joint_angles
from .claims import Claim, verdict
from .config import Reproduction
from .render import md_table

__all__ = [
    "PROBLEM_FILES",
    "CHAINS",
    "complete_model",
    "parameter_count_study",
    "parameter_count_claims",
    "render_parameter_count",
]

#: model files checked (under problems/)
PROBLEM_FILES = ("puma560/model.txt", "gmf_sr110/model.txt", "arm7/model.txt", "rpprr/model.txt")
#: joint sequences of the generic chains
CHAINS = ("R", "P", "RR", "RP", "PP", "RRR", "PPP", "RPP", "RRPR", "PRRP", "RPPRR", "RRRRRR", "RRRRRRR")
POSES, SEED = 60, 0


def complete_model(types: str, seed: int = SEED) -> RobotModel:
    """A generic chain with joints ``types`` (R/P about z) and a complete parameterisation.

    Base and every joint: six identified parameters (rx, ry, rz, tx, ty, tz,
    nominal 0) after random known rotations (x, y in ±180°) and translations
    (±300 mm); tool: identified tx, ty, tz after a random known offset.
    """
    rng = np.random.default_rng(seed)
    lines = ["n,n,n,a,a,a"]

    def el(spec: str, v: float) -> None:
        lines.extend([spec, f"{v:.6f}"])

    six = [f"r,c,i,{a}" for a in "xyz"] + [f"t,c,i,{a}" for a in "xyz"]
    for s in six:
        el(s, 0.0)
    for ty in types:
        el("r,c,k,x", rng.uniform(-180, 180))
        el("r,c,k,y", rng.uniform(-180, 180))
        for a in "xyz":
            el(f"t,c,k,{a}", rng.uniform(-300, 300))
        for s in six:
            el(s, 0.0)
        el(("r" if ty == "R" else "t") + ",a,k,z", 0.0)
    for a in "xyz":
        el(f"t,c,k,{a}", rng.uniform(-100, 100))
    for a in "xyz":
        el(f"t,c,i,{a}", 0.0)
    return parse_model("\n".join(lines) + "\n", f"<complete {types}>")


def _row(kind: str, name: str, model: RobotModel) -> dict:
    Q = model.joints_to_internal(random_joint_angles(model, POSES, np.random.default_rng(SEED + 1)))
    sr = structural_rank(Kinematics(model), model, Q)
    return {
        "kind": kind,
        "robot": name,
        "joints": "".join("R" if e.kind == "R" else "P" for e in model.joints),
        "revolute": model.n_revolute,
        "prismatic": model.n_prismatic,
        "identified_params": model.n_params,
        "formula_N": 4 * model.n_revolute + 2 * model.n_prismatic + 3,
        "structural_rank": int(sr.rank),
        "rank_at_nominal": int(sr.rank_at_eta),
        "poses": POSES,
    }


def parameter_count_study(progress: Callable[[str], None] = print) -> pd.DataFrame:
    """One row per problem file and per generic chain (``parameter_count.csv``).

    ``agree``: the structural rank equals 4R + 2P + 3 (and, for problem files,
    the number of identified parameters).
    """
    rows = []
    for rel in PROBLEM_FILES:
        progress(f"  parameter count: {rel}")
        rows.append(_row("problem file", rel.split("/")[0], load_model(problems_dir() / rel)))
    for types in CHAINS:
        progress(f"  parameter count: complete {types}")
        rows.append(_row("complete parameterisation", f"generic {types}", complete_model(types)))
    df = pd.DataFrame(rows)
    df["agree"] = (df.structural_rank == df.formula_N) & (
        (df.kind != "problem file") | (df.identified_params == df.formula_N)
    )
    return df


def parameter_count_claims(rep: Reproduction) -> list[Claim]:
    """N = 4R + 2P + 3 on every problem and on generic chains."""
    df = rep.tables["parameter_count"]
    files, chains = df[df.kind == "problem file"], df[df.kind != "problem file"]
    pris = df[df.prismatic > 0]
    return [
        Claim(
            "param-count",
            "2.3.2",
            "without orientation data the number of identifiable parameters is N = 4R + 2P + 3 (eq. 2.11)",
            "N = 4R + 2P + 3",
            f"structural rank = formula on {int(files.agree.sum())} of {len(files)} problem files "
            f"({', '.join(f'{r.robot} {r.structural_rank}' for r in files.itertuples())}) and on "
            f"{int(chains.agree.sum())} of {len(chains)} complete generic chains ({len(pris)} with prismatic joints)",
            verdict(bool(df.agree.all()), partly=bool(df.agree.any())),
            "a revolute joint adds 4 independent parameters, a prismatic one 2 (its axis direction), the tool point 3",
        )
    ]


def render_parameter_count(rep: Reproduction) -> list[str]:
    """The parameter-count section of REPORT.md (lines)."""
    df = rep.tables["parameter_count"]
    return [
        "## Number of identifiable parameters, sec. 2.3.2 (`parameter_count.csv`)",
        "",
        f"Structural rank of the position Jacobian (column-normalised, {POSES} random poses, random parameters "
        "near nominal) for every model in `problems/` — including `rpprr`, a synthetic robot with two "
        "prismatic joints — and for complete parameterisations (6 parameters per frame) of random generic "
        "chains:",
        "",
        md_table(
            df,
            ["kind", "robot", "joints", "identified_params", "formula_N", "structural_rank", "agree"],
            ["kind", "robot", "joints", "identified parameters", "4R + 2P + 3", "structural rank", "agree"],
        ),
        "",
        "At the nominal parameters the rank can be lower (`rank_at_nominal`: the PUMA's nominal tool point "
        "on the joint-6 axis is a singular point of an identifiable model).",
        "",
    ]
