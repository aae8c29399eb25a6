"""casadical — robot kinematic calibration with CasADi.

Implements and extends T. W. Ives, *Robot Calibration without Scaling*
(M.S. thesis, Texas A&M, 1995): the chain-of-T-matrices model, the exact
symbolic factorisation ``p = R(r, q)·t + c`` and solvers that exploit it.
"""

from .codegen import ParameterFileError, export_c, read_parameters_csv
from .conditioning import (column_norm_scaling, condition_numbers, conditioning_report, optimal_scaling,
                           pseudo_jacobian, thesis_scaling)
from .data import DataError, Measurements, load_measurements, write_measurements
from .dh import DHError, export_dh, import_dh
from .design import DesignResult, design_poses
from .identifiability import identifiability_report, observability_indices, structural_rank, unidentifiable_directions
from .kinematics import Kinematics
from .model import Element, ModelError, RobotModel, format_model, load_model, parse_model, write_model
from .problems import Problem, get_problem, gmf_theoretical, puma560
from .result import CalibrationResult, Status
from .solvers import METHODS, Options, calibrate
from .synthetic import simulate_measurements
from .uncertainty import UncertaintyResult, parameter_uncertainty, write_correlations_csv
from .urdf import URDFError, export_urdf, import_urdf

__version__ = "0.1.0"

__all__ = [
    "CalibrationResult",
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
