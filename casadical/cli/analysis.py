"""``casadical identifiability`` and ``casadical design``.

``identifiability MODEL DATA.csv`` prints the singular values of J, of the
column-normalised J and of the pseudo-Jacobian J_p, the observability
indices O1–O5, the numerical and structural rank and the unidentifiable
directions; ``--out`` writes them as a long CSV (one row per quantity, with
its unit).

``design MODEL CANDIDATES.csv -k K`` chooses K poses of the candidate file
by D-optimal design and writes those rows (same columns as the input) to
``--out`` (default ``casadical_out/design/poses.csv``).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

from ..data import DataError, load_measurements
from ..kinematics import Kinematics
from ..model import load_model
from ..outputs import atomic_file, atomic_write_csv, preflight
from . import fraction, positive_int
from .options import default_out
from .setup_flags_priors import _add_priors_flags

__all__ = ["register", "cmd_identifiability", "cmd_design", "DESIGN_OUT"]

#: where ``design`` writes the chosen rows without ``--out`` (the casadical_out/<command> convention)
DESIGN_OUT = str(Path(default_out("design")) / "poses.csv")


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def cmd_identifiability(args: argparse.Namespace) -> int:
    """Run ``casadical identifiability``."""
    from ..identifiability import NULL_RTOL, identifiability_report, random_near_nominal

    model, meas, kin, Q = _load_analysis(args, args.data)
    eta = model.eta_nominal
    if args.at == "random":
        eta = random_near_nominal(model, eta, seed=args.seed)
    rtol = NULL_RTOL if args.rtol is None else args.rtol
    prior_lines = _prior_lines(args, kin, model, Q, eta, rtol)  # before the report: a missing σ is an error
    rep = identifiability_report(kin, model, Q, eta, rtol=rtol, seed=args.seed)
    st = rep.structural
    where = "the model's values" if args.at == "nominal" else f"a random point near them (seed {args.seed})"
    print(f"model: {model.source}; data: {meas.source}")
    rp = getattr(kin, "rows_per_pose", 3)
    what = "position + orientation equations (weighted)" if rp == 6 else "position equations"
    print(f"{rep.M} poses, {rp * rep.M} {what}, {model.n_params} parameters; J evaluated at {where}")
    if rp * rep.M < model.n_params:
        print(
            f"warning: fewer equations ({rp * rep.M}) than parameters ({model.n_params}): "
            "J cannot have full rank; measure more poses"
        )
    print("\nsingular values (largest first)")
    print(f"  {'i':>3}  {'J [mixed]':>12}  {'J col-norm [1]':>14}  {'J_p [mm/rad]':>13}")
    for i in range(model.n_params):
        p = rep.sv_Jp[i] if i < rep.sv_Jp.size else float("nan")
        print(f"  {i + 1:>3}  {rep.sv_J[i]:12.5g}  {rep.sv_J_scaled[i]:14.5g}  {'' if math.isnan(p) else f'{p:13.5g}'}")
    print("\nobservability indices (m = number of poses = %d)" % rep.M)
    mats = [k for k in ("J", "J_scaled", "Jp") if k in rep.indices]
    print("  " + f"{'index':<6}" + "".join(f"{k:>14}" for k in mats))
    for idx in ("O1", "O2", "O3", "O4", "O5"):
        print("  " + f"{idx:<6}" + "".join(f"{rep.indices[k][idx]:14.5g}" for k in mats))
    print(
        f"\nrank of the column-normalised J (tolerance {rtol:g}·σmax): {st.rank_at_eta} of {st.n_params}; "
        f"at {len(st.ranks_random)} random points near these values: {st.ranks_random}"
    )
    print(st.verdict)
    if rep.near:
        from ..identifiability import near_message

        print(f"warning: {near_message(rep.near)}")
    if st.directions_at_eta:
        print("\nunidentifiable directions at these values (δη in rad and mm leaving every position unchanged):")
        for d in st.directions_at_eta:
            print(f"  {d.text}    (σ/σmax = {d.sigma_rel:.2g})")
    if st.directions_structural:
        print("\nstructurally unidentifiable directions (at a random point near these values):")
        for d in st.directions_structural:
            print(f"  {d.text}    (σ/σmax = {d.sigma_rel:.2g})")
    if prior_lines:
        print("\n".join(prior_lines))
    from .setup_flags_contacts import contact_notes  # sockets/planes: what no instrument-free row can see

    print("".join(f"\n{n}" for n in contact_notes(args, model)))
    if args.out:
        atomic_write_csv(args.out, rep.table(), [args.model, args.data], float_format="%.10g")
        print(f"\nwrote {args.out}")
    return 0


def _prior_lines(args, kin, model, Q, eta, rtol) -> list[str]:
    """The posterior rank and condition with the prior flags / the model file's priors ([] without)."""
    from ..observations.priors import posterior_identifiability, posterior_report
    from .setup_flags_priors import prior_setup_from_args

    setup = prior_setup_from_args(args, model)
    if setup is None:
        return []
    return posterior_report(posterior_identifiability(kin, model, Q, eta, setup, args.sigma_pos, rtol), setup)


def cmd_design(args: argparse.Namespace) -> int:
    """Run ``casadical design``."""
    from ..design import design_poses

    model, cand, kin, Q = _load_analysis(args, args.candidates)
    at = "given" if args.at == "nominal" else "random"
    res = design_poses(kin, model, Q, args.k, at=at, polish=args.polish, seed=args.seed, solver=args.solver)
    del Q
    for msg in res.messages:
        print(f"note: {msg}")
    header, chosen, n_body = _chosen_rows(Path(args.candidates), res.indices)
    if n_body != cand.M:  # pragma: no cover - load_measurements and the reader skip the same blank rows
        raise DataError(f"{args.candidates}: could not match the candidate rows to the loaded poses")
    print(
        f"chose {res.K} of {cand.M} candidate poses (D-optimal relaxation with {res.solver}, "
        f"rounding{', exchange polish: %d swaps' % res.swaps if args.polish else ''})"
    )
    print(
        f"log det of the column-normalised information matrix: {res.logdet:.6g} "
        f"(relaxation bound {res.logdet_relaxation:.6g}, after rounding {res.logdet_rounded:.6g}); "
        f"D-efficiency ≥ {res.efficiency:.4f}"
    )
    # named by their pose label (1, 2, ... in file order without a pose column), as in every other output
    print("chosen poses: " + ", ".join(str(cand.pose[int(i)]) for i in res.indices))
    if args.out:
        if args.out == DESIGN_OUT:  # the default's folder, made only once there is something to write
            Path(DESIGN_OUT).parent.mkdir(parents=True, exist_ok=True)
        with atomic_file(args.out, [args.model, args.candidates]) as tmp, open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows(chosen)
        print(f"wrote {args.out}")
    return 0


def _load_analysis(args: argparse.Namespace, data_path: str):
    """Check ``--out``, load the model and the poses (positions optional) and build the analysis kinematics.

    Returns (model, poses, kinematics, Q): the analyses need only the joint values in internal
    units, so ``poses`` keeps just the file's name, the pose labels and their count (the data is
    held once, not also in file units with the measured positions).
    """
    if args.out is not None:
        preflight(args.out, [args.model, data_path], folder=False)
    model = load_model(args.model)
    meas = load_measurements(data_path, model, require_positions=False)
    if model.n_params == 0:
        raise ValueError(f"{model.source}: the model has no identified parameters (no 'i' T matrices)")
    Q = meas.q_internal(model)
    poses = argparse.Namespace(source=meas.source, pose=meas.pose, M=meas.M)
    return model, poses, _analysis_kinematics(model, args), Q


def _analysis_kinematics(model, args):
    """Kinematics, or weighted position + orientation rows when orientation is measured.

    Orientation rows are used with ``--orientation joint`` or, by default, when
    the model's first line marks orientation as measured; σ from
    ``--sigma-pos``/``--sigma-rot`` combine mm and rad (default 1 mm ≙ 1 mrad).
    """
    from ..solvers.rows import DEFAULT_ANALYSIS_SIGMA, StackedKinematics

    if len(model.tool_groups) > 1:  # one tool block per target: every target's position rows
        from ..observations.targets import TargetsKinematics

        return TargetsKinematics(model)
    kin = Kinematics(model)
    use = args.orientation == "joint" or (args.orientation is None and model.has_orientation)
    if not use:
        if args.sigma_pos is not None or args.sigma_rot is not None:
            print("note: position rows only: a common σ does not change singular-value ratios or ranks")
        return kin
    sp = DEFAULT_ANALYSIS_SIGMA[0] if args.sigma_pos is None else args.sigma_pos
    sr = DEFAULT_ANALYSIS_SIGMA[1] if args.sigma_rot is None else math.radians(args.sigma_rot)
    if args.sigma_pos is None or args.sigma_rot is None:
        print(
            f"note: orientation rows weighted with σ_pos {sp:g} mm, σ_rot {math.degrees(sr):.4g}° "
            "(give --sigma-pos MM and --sigma-rot DEG to set them)"
        )
    return StackedKinematics(kin, sp, sr)


def _fit_args(p) -> None:
    p.add_argument(
        "--orientation",
        choices=("joint", "none"),
        default=None,
        help="add weighted orientation rows (default: when the model's first line marks orientation as measured)",
    )
    p.add_argument("--sigma-pos", type=float, default=None, metavar="MM", help="σ of x, y, z (mm)")
    p.add_argument(
        "--sigma-rot", type=float, default=None, metavar="DEG", help="σ of each axis of the rotation residual (deg)"
    )


def _chosen_rows(path: Path, indices) -> tuple[list[str], list[list[str]], int]:
    """Header, the chosen non-blank data rows (cells as written, in ``indices`` order) and the row count.

    Streams the file (10⁶ candidate rows are never all held as text); a
    Parquet file's rows are formatted from its values.
    """
    from ..tabular import is_parquet

    want = {int(i): k for k, i in enumerate(indices)}
    out: list = [None] * len(want)
    if is_parquet(path):  # record batch by batch: only the chosen rows are turned into Python values
        import pyarrow.parquet as pq

        pf = pq.ParquetFile(path)
        a = 0
        for batch in pf.iter_batches():
            hit = [i for i in range(a, a + batch.num_rows) if i in want]
            if hit:
                rows = batch.take([i - a for i in hit]).to_pylist()
                for i, row in zip(hit, rows):
                    out[want[i]] = [repr(v) if isinstance(v, float) else str(v) for v in row.values()]
            a += batch.num_rows
        return list(pf.schema_arrow.names), out, a
    n = -1
    header: list[str] = []
    with open(path, newline="", encoding="utf-8-sig") as fh:
        for r in csv.reader(fh):
            if not any(c.strip() for c in r):
                continue
            if n < 0:
                header = r
            elif n in want:
                out[want[n]] = r
            n += 1
    return header, out, n


def register(sub) -> None:
    """Add the ``identifiability`` and ``design`` subcommands."""
    p = sub.add_parser(
        "identifiability",
        help="singular values, observability indices, unidentifiable directions",
        description="Identifiability of the model's parameters from a pose set: singular values "
        "of J, of the column-normalised J and of J_p, observability indices O1-O5 "
        "(m = number of poses), numerical and structural rank, null directions.",
    )
    p.add_argument("model", help="model file (appendix B.1 format)")
    p.add_argument("data", help="measurement or candidate CSV (q1..qn; x,y,z optional)")
    p.add_argument("--out", help="write the table (one row per singular value / index, with units) to this CSV")
    p.add_argument(
        "--at",
        choices=("nominal", "random"),
        default="nominal",
        help="evaluate J at the model's values (default) or at a random point near them "
        "(rotations σ 1e-2 rad, translations σ 1 mm)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random points (default 0)")
    p.add_argument(
        "--rtol",
        type=fraction,
        default=None,
        help="rank tolerance relative to σmax of the column-normalised J (default 1e-8)",
    )
    _fit_args(p)
    _add_priors_flags(p)
    from .setup_flags_contacts import _add_contacts_flags

    _add_contacts_flags(p)
    p.set_defaults(func=cmd_identifiability)

    d = sub.add_parser(
        "design",
        help="choose K poses of a candidate set by D-optimal design",
        description="D-optimal pose selection: convex relaxation (cvxpy), rounding to the K "
        "largest weights and optional exchange polish. Writes the chosen rows of "
        "the candidate CSV unchanged.",
    )
    d.add_argument("model", help="model file (appendix B.1 format); its values are where J is evaluated")
    d.add_argument("candidates", help="candidate CSV in the measurement schema (x,y,z may be absent)")
    d.add_argument("-k", "--k", type=positive_int, required=True, help="number of poses to choose")
    d.add_argument(
        "--out",
        default=DESIGN_OUT,
        metavar="POSES.csv",
        help=f"CSV the chosen rows are written to (default: {DESIGN_OUT}, its folder created if needed)",
    )
    d.add_argument("--polish", action="store_true", help="improve the rounded design by exchanges")
    d.add_argument(
        "--at",
        choices=("nominal", "random"),
        default="nominal",
        help="evaluate J at the model's values (default; a singular point is replaced by a random "
        "point near it) or at a random point near them",
    )
    d.add_argument("--seed", type=int, default=0, help="seed of the random point (default 0)")
    d.add_argument("--solver", choices=("CLARABEL", "SCS"), default=None, help="cvxpy solver of the relaxation")
    _fit_args(d)
    d.set_defaults(func=cmd_design)
