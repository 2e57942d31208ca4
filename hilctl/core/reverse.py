"""Reverse needle model: the corrective force F* for a desired tip deflection (Eq 18–19).

The per-cycle use in the control loop: the tip has been measured up to the current depth d
(the cut path); the force reference is the F* that puts the tip at δ_e at depth d + Δd,
after the removal rules of spec §2 (the force is removed beyond d_l2, and an F* beyond F_max
is removed rather than clipped, because it means the model cannot reach δ_e with an
admissible force).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from hilctl.core.needle import CutPath, RitzModel


class Removal(StrEnum):
    """Why the reverse model's force was set to zero (empty: it was not)."""

    NONE = ""
    OVER_MAX_FORCE = "over_max_force"
    PAST_STOP_DEPTH = "past_stop_depth"
    NOT_FINITE = "not_finite"


@dataclass(frozen=True)
class RemovalRules:
    """F* > F_max → 0; d > d_l2 → 0 (spec §2). Forces N, depths mm."""

    max_force_n: float = 4.0
    force_stop_depth_mm: float = 60.0

    def apply(self, force_n: float, depth_mm: float) -> tuple[float, Removal]:
        """The force to apply at insertion depth ``depth_mm`` and the removal reason."""
        if not math.isfinite(force_n):
            return 0.0, Removal.NOT_FINITE
        if depth_mm > self.force_stop_depth_mm:
            return 0.0, Removal.PAST_STOP_DEPTH
        if abs(force_n) > self.max_force_n:
            return 0.0, Removal.OVER_MAX_FORCE
        return force_n, Removal.NONE


@dataclass(frozen=True)
class ForceReference:
    """One reverse-model result: the raw F*, the force after the rules, and why."""

    raw_force_n: float
    force_n: float
    removal: Removal


class ReverseModel:
    """F* from the measured tip history (the cut path) and a target at the next depth."""

    def __init__(self, model: RitzModel, rules: RemovalRules) -> None:
        self.model = model
        self.rules = rules

    def reference(
        self,
        cut_path: CutPath,
        next_depth_mm: float,
        tip_target_mm: float,
        cutting_force_n: float | None = None,
    ) -> ForceReference:
        """F* that brings the tip from the cut path's last point to ``tip_target_mm``.

        ``cut_path`` ends at the current tip; ``next_depth_mm`` is d + Δd. Raises nothing:
        a singular system gives a NOT_FINITE removal.
        """
        l = self.model.params.guide_to_tissue_mm + next_depth_mm
        try:
            system = self.model.system(l, cut_path)
            raw, _ = self.model.solve_reverse(system, tip_target_mm, cutting_force_n)
        except (ValueError, ArithmeticError):
            raw = math.nan
        force, removal = self.rules.apply(raw, next_depth_mm)
        return ForceReference(raw, force, removal)

    def apply(self, raw_force_n: float, next_depth_mm: float) -> ForceReference:
        """The removal rules on an F* computed by the caller (e.g. with
        :meth:`RitzModel.reverse_to`)."""
        force, removal = self.rules.apply(raw_force_n, next_depth_mm)
        return ForceReference(raw_force_n, force, removal)
