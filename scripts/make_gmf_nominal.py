"""Write problems/gmf_sr110/nominal.txt from the perturbed appendix B.2 model.

The thesis (sec. 5.1) perturbed the manufacturer's nominal model by small
random amounts (about ±1–2° and ±1–3 mm) and calibrated back to it. The
nominal values are not printed, so we remove the perturbations by the rule of
:func:`casadical.problems.gmf_nominal_rule`: rotations → 0°, translations
within ±5 mm → 0, larger translations → nearest multiple of 10 mm.
"""

from dataclasses import replace

from casadical.model import RobotModel, load_model, write_model
from casadical.problems import gmf_nominal_rule, problems_dir


def main() -> None:
    d = problems_dir() / "gmf_sr110"
    m = load_model(d / "model.txt")
    els = [
        replace(e, value=gmf_nominal_rule(e.value, e.kind)) if (e.is_identified and not e.is_active) else e
        for e in m.elements
    ]
    nom = RobotModel(m.flags, tuple(els), str(d / "nominal.txt"))
    write_model(
        nom,
        d / "nominal.txt",
        title="GMF SR-110 nominal model (treated as the actual robot in sec. 5.1)\n"
        "written by scripts/make_gmf_nominal.py from model.txt (appendix B.2)",
    )
    print(d / "nominal.txt")


if __name__ == "__main__":
    main()
