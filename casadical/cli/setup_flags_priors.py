"""``--prior NAME=SIGMA[,…]``, ``--prior-rot DEG``, ``--prior-trans MM`` and ``--no-file-priors``.

The flags of ``calibrate`` and ``identifiability`` that pull parameters toward
their nominal values (:mod:`casadical.observations.priors`), and the setup
they build from them and the model file's ``sigma=`` annotations.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover - imported when used: the CLI starts without the observation layer
    from ..observations.priors import PriorSetup
    from ..observations.setup import Setup

__all__ = ["_add_priors_flags", "_priors_setups", "prior_setup_from_args"]


def _prior_list(text: str) -> dict[str, float]:
    from ..observations.priors import parse_prior_list

    try:
        return parse_prior_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (v > 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a prior σ > 0, got {text!r}")
    return v


def _add_priors_flags(p: argparse.ArgumentParser) -> None:
    """Add the prior flags to a subcommand's parser."""
    g = p.add_argument_group("priors toward the nominal values (a MAP estimate; docs/setups/priors.md)")
    g.add_argument(
        "--prior",
        action="append",
        type=_prior_list,
        metavar="NAME=SIGMA[,NAME=SIGMA...]",
        help="prior σ of named parameters in their file unit (deg, mm), repeatable; wins over the others",
    )
    g.add_argument(
        "--prior-rot",
        type=_positive,
        metavar="DEG",
        help="prior σ of every identified rotation except the base block's (deg)",
    )
    g.add_argument(
        "--prior-trans",
        type=_positive,
        metavar="MM",
        help="prior σ of every identified translation except the base block's (mm)",
    )
    g.add_argument("--no-file-priors", action="store_true", help="ignore the model file's sigma= priors")


def prior_setup_from_args(args: argparse.Namespace, model) -> PriorSetup | None:
    """The prior setup the flags and the model file ask for, or None when there is no prior."""
    from ..observations.priors import PriorSetup, prior_sigmas

    named: dict[str, float] = {}
    for d in getattr(args, "prior", None) or []:
        named.update(d)
    sig = prior_sigmas(
        model,
        named,
        getattr(args, "prior_rot", None),
        getattr(args, "prior_trans", None),
        use_file=not getattr(args, "no_file_priors", False),
    )
    return PriorSetup(sig) if sig else None


def _priors_setups(args: argparse.Namespace, model, meas) -> list[Setup]:
    """``[PriorSetup]`` when there are priors (checked against the measurement σ), else ``[]``."""
    from ..observations.priors import check_measurement_sigma
    from ..observations.stack import decide_orientation

    s = prior_setup_from_args(args, model)
    if s is None:
        return []
    joint = meas.p is not None and decide_orientation(model, meas, getattr(args, "orientation", None)) == "joint"
    check_measurement_sigma(meas, getattr(args, "sigma_pos", None), getattr(args, "sigma_rot", None), joint)
    return [s]
