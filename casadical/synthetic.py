"""Synthetic measurements from a model with known parameters (thesis sec. 5.1)."""

from __future__ import annotations

import numpy as np

from .data import Measurements
from .kinematics import Kinematics
from .model import RobotModel

__all__ = ["simulate_measurements", "random_joint_angles", "DEFAULT_JOINT_RANGE_DEG"]

#: default range of every revolute joint for random poses, degrees
DEFAULT_JOINT_RANGE_DEG = (-90.0, 90.0)


def random_joint_angles(
    model: RobotModel,
    M: int,
    rng: np.random.Generator,
    joint_range_deg: tuple[float, float] = DEFAULT_JOINT_RANGE_DEG,
    prismatic_range_mm: tuple[float, float] = (0.0, 300.0),
) -> np.ndarray:
    """Uniform random joint values in file units (deg / mm), shape (M, n)."""
    cols = []
    for e in model.joints:
        lo, hi = joint_range_deg if e.kind == "R" else prismatic_range_mm
        cols.append(rng.uniform(lo, hi, M))
    return np.column_stack(cols)


def simulate_measurements(
    model: RobotModel,
    M: int,
    seed: int = 0,
    noise_mm: float = 0.0,
    noise: str = "uniform",
    eta=None,
    q_deg: np.ndarray | None = None,
    joint_range_deg: tuple[float, float] = DEFAULT_JOINT_RANGE_DEG,
    kin: Kinematics | None = None,
    noise_rot_deg: float = 0.0,
) -> Measurements:
    """Theoretical measurements: forward solutions of ``model`` at random joints.

    Parameters
    ----------
    model : RobotModel
        The "actual" robot.
    M : int
        Number of poses.
    seed : int
        Seed of ``numpy.random.default_rng`` (joints first, then noise).
    noise_mm : float
        Size of the artificial measurement error added to x, y, z.
    noise : {'uniform', 'gaussian'}
        ``uniform``: each coordinate uniform in [−noise_mm, noise_mm] (the
        thesis's "about 0.2 mm or less"); ``gaussian``: standard deviation noise_mm.
    eta : array, optional
        Parameters (internal units); default the model's values.
    q_deg : array (M, n), optional
        Joint values to use instead of random ones.
    noise_rot_deg : float
        Size of the rotation error: the measured frame is R·exp([φ]×) with each
        component of φ (tool frame) drawn like the position noise, in degrees.
        Drawn after the position noise, so position-only runs are unchanged.
    """
    rng = np.random.default_rng(seed)
    kin = kin or Kinematics(model)
    q = random_joint_angles(model, M, rng, joint_range_deg) if q_deg is None else np.asarray(q_deg, float)
    eta = model.eta_nominal if eta is None else np.asarray(eta, float)
    T = kin.fk_batch(eta, model.joints_to_internal(q))
    p = T[:, :3, 3].copy()
    if noise_mm > 0:
        if noise == "uniform":
            p += rng.uniform(-noise_mm, noise_mm, p.shape)
        elif noise == "gaussian":
            p += rng.normal(0.0, noise_mm, p.shape)
        else:
            raise ValueError(f"noise must be 'uniform' or 'gaussian', got {noise!r}")
    R = T[:, :3, :3].copy()
    if noise_rot_deg > 0:
        from scipy.spatial.transform import Rotation

        s = np.radians(noise_rot_deg)
        phi = rng.uniform(-s, s, (M, 3)) if noise == "uniform" else rng.normal(0.0, s, (M, 3))
        R = R @ Rotation.from_rotvec(phi).as_matrix()
    return Measurements(q, p, R, None, f"<simulated {model.source} M={M} seed={seed}>")
