"""``calibrate`` with sockets and planes: the ``--distance`` flag and the setups of a file's contact rows.

The data file's ``point`` / ``plane`` columns (:mod:`casadical.contact_data`) make the rows socket or
plane contacts; ``--distance A,B,MM[,SIGMA_MM]`` (repeatable) adds a known distance between the
locations of sockets A and B (docs/setups/contacts.md).
"""

from __future__ import annotations

import argparse
import math

from ..observations.contacts import Distance, FixedPointSetup, PlaneSetup
from ..observations.setup import Setup

__all__ = ["_add_contacts_flags", "_contacts_setups", "parse_distance", "contact_notes"]


def parse_distance(text: str) -> Distance:
    """``A,B,MM[,SIGMA_MM]`` → :class:`~casadical.observations.contacts.Distance`."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (3, 4) or not parts[0] or not parts[1]:
        raise argparse.ArgumentTypeError(f"expected A,B,MM[,SIGMA_MM] (two socket labels and mm), got {text!r}")
    try:
        vals = [float(v) for v in parts[2:]]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected A,B,MM[,SIGMA_MM] with numbers in mm, got {text!r}") from None
    if not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"the distance and its σ must be finite and > 0 mm, got {text!r}")
    return Distance(parts[0], parts[1], vals[0], vals[1] if len(vals) == 2 else None)


def _add_contacts_flags(parser: argparse.ArgumentParser) -> None:
    """``--distance`` (repeatable)."""
    parser.add_argument(
        "--distance",
        action="append",
        type=parse_distance,
        default=None,
        metavar="A,B,MM[,SIGMA_MM]",
        help="a known distance between the sockets of point labels A and B (mm; exact, or ± SIGMA_MM): "
        "fixes the scale, which sockets alone cannot determine (repeatable; docs/setups/contacts.md)",
    )


def _contacts_setups(args, model, meas) -> list[Setup]:
    """The socket and plane setups of the data's contact rows (``meas.contacts``), with ``args.distance``."""
    contacts = getattr(meas, "contacts", None)
    distances = list(getattr(args, "distance", None) or [])
    if contacts is None or not (contacts.points or contacts.planes):
        if distances:
            raise ValueError(f"{meas.source}: --distance needs socket rows (a 'point' column with labels)")
        return []
    out: list[Setup] = []
    if contacts.points:
        try:
            out.append(FixedPointSetup(contacts.points, distances))
        except ValueError as exc:
            raise ValueError(f"{meas.source}: {exc}") from None
    elif distances:
        raise ValueError(f"{meas.source}: --distance needs socket rows (a 'point' column with labels)")
    if contacts.planes:
        out.append(PlaneSetup(contacts.planes))
    return out


def contact_notes(args, model) -> list[str]:
    """For ``identifiability``: with socket/plane rows in ``args.data``, what their stacked rows determine.

    The analysis above it is of the tool positions at the file's configurations (as if measured); these
    lines say what the sockets and planes cannot determine (the base transform; the scale without a
    known distance), which parameters are fixed for it, and the rank of the setups' own rows.
    """
    import warnings

    from ..contact_data import has_contact_columns, load_contacts
    from ..identifiability import numerical_rank
    from ..problem import Options, prepare

    if not has_contact_columns(args.data):
        return []
    meas = load_contacts(args.data, model)
    setups = _contacts_setups(args, model, meas)
    if not setups:
        return []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the same text is in prep.messages
        prep = prepare(model, meas, Options(), setups=setups)
    _, J = prep.jacobian(prep.eta0)
    n = prep.free_model.n_params
    lines = [f"with the instrument-free rows ({'; '.join(s.describe() for s in setups)}):"]
    lines += [f"  {m}" for m in prep.messages]
    lines.append(
        f"  rank of their stacked rows at the start: {numerical_rank(J)} of {n} free parameters "
        f"({prep.n_rows} rows; the setups' own parameters included)"
    )
    return lines
