"""casadical — robot kinematic calibration with CasADi.

Implements and extends T. W. Ives, *Robot Calibration without Scaling*
(M.S. thesis, Texas A&M, 1995): the chain-of-T-matrices model, the exact
symbolic factorisation ``p = R(r, q)·t + c`` and solvers that exploit it.
"""

from .data import DataError, Measurements, load_measurements, write_measurements
from .kinematics import Kinematics
from .model import Element, ModelError, RobotModel, format_model, load_model, parse_model, write_model
from .problems import Problem, get_problem, gmf_theoretical, puma560
from .result import CalibrationResult, Status
from .synthetic import simulate_measurements

__version__ = "0.1.0"

__all__ = [
    "CalibrationResult",
    "DataError",
    "Element",
    "Kinematics",
    "Measurements",
    "ModelError",
    "Problem",
    "RobotModel",
    "Status",
    "format_model",
    "get_problem",
    "gmf_theoretical",
    "load_measurements",
    "load_model",
    "parse_model",
    "puma560",
    "simulate_measurements",
    "write_measurements",
    "write_model",
]
