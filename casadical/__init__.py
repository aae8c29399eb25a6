"""casadical — robot kinematic calibration with CasADi.

Implements and extends T. W. Ives, *Robot Calibration without Scaling*
(M.S. thesis, Texas A&M, 1995): the chain-of-T-matrices model, the exact
symbolic factorisation ``p = R(r, q)·t + c`` and solvers that exploit it.
"""

from __future__ import annotations

import importlib
import importlib.util

# Public names are imported on first use (PEP 562): ``import casadical`` stays cheap for the CLI, whose
# commands need only a few of the modules (dh, urdf, codegen, design, ... cost ~0.25 s at start-up).
_LAZY = {
    "compensation": ("CompensationResult", "compensate"),
    "codegen": ("ParameterFileError", "export_c", "read_parameters_csv"),
    "conditioning": (
        "column_norm_scaling",
        "condition_numbers",
        "conditioning_report",
        "optimal_scaling",
        "pseudo_jacobian",
        "thesis_scaling",
    ),
    "data": ("DataError", "Measurements", "load_measurements", "write_measurements"),
    "dh": ("DHError", "export_dh", "import_dh"),
    "design": ("DesignResult", "design_poses"),
    "identifiability": (
        "identifiability_report",
        "observability_indices",
        "structural_rank",
        "unidentifiable_directions",
    ),
    "kinematics": ("Kinematics",),
    "model": ("Element", "ModelError", "RobotModel", "format_model", "load_model", "parse_model", "write_model"),
    "problems": ("Problem", "get_problem", "gmf_theoretical", "puma560"),
    "result": ("CalibrationResult", "Status"),
    "solvers": ("METHODS", "Options", "calibrate"),
    "synthetic": ("simulate_measurements",),
    "uncertainty": ("UncertaintyResult", "parameter_uncertainty", "write_correlations_csv"),
    "urdf": ("URDFError", "export_urdf", "import_urdf"),
}
_WHERE = {name: mod for mod, names in _LAZY.items() for name in names}


def __getattr__(name: str):
    mod = _WHERE.get(name)
    if mod is not None:
        value = getattr(importlib.import_module(f".{mod}", __name__), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    if not name.startswith("_") and importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f".{name}", __name__)  # ``casadical.solvers`` as before: a submodule
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__version__ = "0.1.0"

__all__ = [
    "CalibrationResult",
    "CompensationResult",
    "DHError",
    "DataError",
    "DesignResult",
    "Element",
    "Kinematics",
    "METHODS",
    "Measurements",
    "ModelError",
    "Options",
    "ParameterFileError",
    "Problem",
    "RobotModel",
    "Status",
    "URDFError",
    "UncertaintyResult",
    "calibrate",
    "column_norm_scaling",
    "compensate",
    "condition_numbers",
    "conditioning_report",
    "design_poses",
    "export_c",
    "export_dh",
    "export_urdf",
    "format_model",
    "get_problem",
    "gmf_theoretical",
    "identifiability_report",
    "import_dh",
    "import_urdf",
    "load_measurements",
    "load_model",
    "observability_indices",
    "optimal_scaling",
    "parameter_uncertainty",
    "parse_model",
    "pseudo_jacobian",
    "puma560",
    "read_parameters_csv",
    "simulate_measurements",
    "structural_rank",
    "thesis_scaling",
    "unidentifiable_directions",
    "write_correlations_csv",
    "write_measurements",
    "write_model",
]
