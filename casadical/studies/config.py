"""Sizes and seeds of the thesis reproduction, and the container of what it computed."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

__all__ = ["ReproduceConfig", "Reproduction"]


@dataclass
class ReproduceConfig:
    """Sizes and seeds of the reproduction.

    Attributes
    ----------
    quick : bool
        Reduced mode (fewer fresh poses, sensitivity cells, precision cells, starts, subsets).
    gmf_M : int
        Poses of the GMF theoretical data (the thesis does not state M).
    gmf_seed : int
        Seed of the GMF joint angles (and, after them, of the noise).
    gmf_joint_range_deg : tuple
        Range of every GMF joint, degrees (the thesis does not state it).
    noise_mm : float
        Half-width of the uniform error added to each of x, y, z.
    fresh_poses : int
        Poses, not used for calibration, on which GMF models are compared.
    fresh_seed : int
    units : tuple of str
        Length units of the precision study.
    sens_M, sens_range_deg, sens_seeds : tuples
        Grid of the GMF conditioning sensitivity study (range as half-width).
    stopping_iters : int
        Largest iteration count of the PUMA stopping study.
    multistart_levels : tuple of (deg, mm)
        Start-error levels of the multi-start study (sec. 3.3).
    multistart_starts : int
        Random starts per robot and level.
    pose_counts_puma, pose_counts_synthetic : tuples of int
        Numbers of calibration poses of the pose-count study (sec. 2.2).
    pose_subsets : int
        Random subsets (PUMA) or data sets (synthetic) per pose count.
    """

    quick: bool = False
    gmf_M: int = 30
    gmf_seed: int = 0
    gmf_joint_range_deg: tuple[float, float] = (-90.0, 90.0)
    noise_mm: float = 0.2
    fresh_poses: int = 1000
    fresh_seed: int = 12345
    units: tuple[str, ...] = ("mm", "m", "inch")
    precisions: tuple[str, ...] = ("float64", "float32")
    linear_solvers: tuple[str, ...] = ("qr", "normal")
    scalings: tuple[str, ...] = ("none", "thesis")
    implementations: tuple[str, ...] = ("casadical", "naive")
    sens_M: tuple[int, ...] = (10, 15, 20, 30, 60, 100)
    sens_range_deg: tuple[float, ...] = (30.0, 45.0, 90.0, 180.0)
    sens_seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    stopping_iters: int = 20
    multistart_levels: tuple[tuple[float, float], ...] = ((15.0, 100.0), (30.0, 300.0), (45.0, 1000.0))
    multistart_starts: int = 20
    pose_counts_puma: tuple[int, ...] = (10, 12, 15, 18, 21, 24)
    pose_counts_synthetic: tuple[int, ...] = (10, 15, 20, 30, 60, 100, 200)
    pose_subsets: int = 20

    @classmethod
    def full(cls) -> ReproduceConfig:
        """The configuration of the committed ``results/``."""
        return cls()

    @classmethod
    def quick_mode(cls) -> ReproduceConfig:
        """A reduced configuration that runs end to end in well under two minutes."""
        return cls(
            quick=True,
            fresh_poses=50,
            units=("mm", "inch"),
            sens_M=(15, 30),
            sens_range_deg=(45.0, 90.0),
            sens_seeds=(0,),
            stopping_iters=8,
            multistart_levels=((30.0, 300.0),),
            multistart_starts=6,
            pose_counts_puma=(12, 24),
            pose_counts_synthetic=(15, 60),
            pose_subsets=3,
        )


@dataclass
class Reproduction:
    """Everything :func:`casadical.studies.reproduce.reproduce` computed (tables, facts, claims, paths)."""

    config: ReproduceConfig
    out: Path
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    facts: dict[str, Any] = field(default_factory=dict)
    claims: list = field(default_factory=list)
    paths: dict[str, Path] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
