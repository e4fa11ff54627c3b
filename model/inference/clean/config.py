"""The settings of the mask cleaning and what it reports: the rules' names, ``CleanConfig``,
``CleanResult`` and the error for a mask left empty."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

RULES = ("plane", "flying", "discontinuity", "rim", "small", "diameter")


@dataclass(frozen=True)
class CleanConfig:
    jump_m: float = 0.01
    jump_per_m2: float = 0.01
    flying_px: int = 1
    plane_ring_px: tuple[int, int] = (3, 15)
    plane_tolerance_m: float = 0.005
    plane_min_inliers: float = 0.6
    plane_normal_cos: float = 0.8
    plane_iterations: int = 64
    min_component_fraction: float = 0.05
    min_component_points: int = 10
    attached_m: float = 0.015
    rim_ratio: float = 0.3
    rim_gap: float = 0.5
    diameter_margin: float = 1.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("jump_m", "jump_per_m2", "flying_px", "plane_tolerance_m", "min_component_fraction",
                     "diameter_margin", "rim_ratio", "rim_gap"):
            if getattr(self, name) < 0:
                raise ValueError(f"clean {name} must be ≥ 0, got {getattr(self, name)}")
        lo, hi = self.plane_ring_px
        if not 0 <= lo < hi:
            raise ValueError(f"clean plane_ring_px must satisfy 0 ≤ inner < outer, got {self.plane_ring_px}")


@dataclass
class CleanResult:
    """``mask (H, W)`` bool: the kept pixels (all with depth); ``valid``: masked pixels with depth;
    ``dropped``: pixels removed by each rule, in RULES order."""

    mask: np.ndarray
    valid: int
    dropped: dict[str, int] = field(default_factory=dict)

    @property
    def emptied_by(self) -> str | None:
        """The rule that removed the last pixels, when nothing is left (and something was there)."""
        if self.mask.any() or self.valid == 0:
            return None
        return next(r for r in reversed(RULES) if self.dropped.get(r, 0) > 0)


class EmptyAfterCleaning(ValueError):
    """Every valid masked pixel was dropped; ``rule`` is the one that dropped the last of them."""

    def __init__(self, result: CleanResult):
        self.rule = result.emptied_by
        super().__init__(f"all {result.valid} masked pixels with depth were dropped by the mask cleaning "
                         f"(the '{self.rule}' rule removed the last {result.dropped[self.rule]}); "
                         f"dropped per rule: {result.dropped}")
