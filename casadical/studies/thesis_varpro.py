"""The new method in modern terms: variable projection with Kaufman's Jacobian (checked at the PUMA solution)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .common import param_errors, quiet_calibrate, quiet_prepare
from .config import Reproduction
from .render import g

__all__ = ["varpro_checks", "render_varpro"]


def varpro_checks(puma: dict[str, Any]) -> dict[str, float]:
    """At the PUMA solution: J_p = −(Kaufman Jacobian); size of the Golub–Pereyra extra term;
    two-step = undamped Gauss–Newton with Kaufman's Jacobian."""
    from ..solvers.common import project_out, separable_pieces
    from ..solvers.varpro import golub_pereyra_jacobian, kaufman_jacobian

    pu = puma["problem"]
    prep = quiet_prepare(pu.model, pu.data)
    fm = prep.free_model
    eta = puma["results"]["two-step"].eta[prep.free]
    r, _ = fm.split(eta)
    sp = separable_pieces(prep.kin, fm, r, prep.Q, prep.y)
    Jp = project_out(prep.kin.drc_batch(r, sp["t"], prep.Q), sp["Q"])
    JK, _ = kaufman_jacobian(prep.kin, r, prep.Q, prep.y, sp)
    JG, _ = golub_pereyra_jacobian(prep.kin, r, prep.Q, prep.y, sp)
    gn = quiet_calibrate(pu.model, pu.data, "varpro", jacobian="kaufman", damping="none")
    two = puma["results"]["two-step"]
    return {
        "jp_vs_kaufman_rel": float(np.linalg.norm(Jp + JK) / np.linalg.norm(Jp)),
        "gp_term_rel": float(np.linalg.norm(JG - JK) / np.linalg.norm(JK)),
        "gn_kaufman_iterations": int(gn.iterations),
        "two_step_iterations": int(two.iterations),
        "gn_kaufman_max_param_diff_deg": param_errors(pu.model, gn.eta, two.eta)[0],
        "gn_kaufman_max_param_diff_mm": param_errors(pu.model, gn.eta, two.eta)[1],
    }


def render_varpro(rep: Reproduction) -> list[str]:
    """The "modern terms" section of REPORT.md (lines)."""
    vp = rep.facts["varpro"]
    return [
        "## The new method in modern terms",
        "",
        "The tool position is linear in the translational parameters t for fixed rotational parameters r "
        "(eq. 4.1–4.2): P_B = R_B(r)·t + c_B(r). This is a *separable* nonlinear least-squares problem, and the "
        "thesis's procedure is **variable projection** (Golub & Pereyra 1973) with **Kaufman's (1975) Jacobian**:",
        "",
        "* Step 1 (sec. 4.1) eliminates t: t(r) = R_B⁺(P_B − c_B), leaving the projected residual "
        "ρ(r) = P⊥(r)·(P_B − c_B(r)) with P⊥ = I − R_B R_B⁺.",
        "* Step 2 (sec. 4.2): eq. 4.9 gives ∂t/∂r_j = −R_B⁺ (∂R_B/∂r_j) t, so eq. 4.8 is "
        "J_p = P⊥ · ∂(R_B t + c_B)/∂r — exactly Kaufman's approximation of ∂ρ/∂r (up to sign). The exact "
        "Golub–Pereyra Jacobian adds the term −(R_B⁺)ᵀ(∂R_B/∂r)ᵀρ, which vanishes when the residual ρ does.",
        "* The two-step iteration J_p Δr = E_N is therefore **Gauss–Newton on the variable-projection functional "
        "½‖ρ(r)‖² with Kaufman's Jacobian**; it has the same minimisers as the full problem in (r, t).",
        "",
        f"Checked at the PUMA solution: ‖J_p + J_Kaufman‖/‖J_p‖ = {g(vp['jp_vs_kaufman_rel'], 2)}; the "
        f"Golub–Pereyra term is {g(vp['gp_term_rel'], 2)} of ‖J_Kaufman‖ (small because the residual is); "
        f"undamped Gauss–Newton with Kaufman's Jacobian (`varpro`, `damping='none'`) takes "
        f"{vp['gn_kaufman_iterations']} iterations against the two-step method's {vp['two_step_iterations']}, and "
        f"their parameters agree to {g(vp['gn_kaufman_max_param_diff_deg'], 2)}° / "
        f"{g(vp['gn_kaufman_max_param_diff_mm'], 2)} mm. The condition-number gain is the classical one of variable "
        "projection: the N_R-column J_p carries only one kind of unit, while the well-conditioned linear "
        "sub-problem (R_B) is solved exactly.",
        "",
    ]
