"""A quasi-static insertion with the Ritz model (spec §2): a force profile, the depth grid,
and the steps from one depth to another, each solved to self-consistency with the cut path
it appends to."""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np

from hilctl.core.needle.basis import FloatArray
from hilctl.core.needle.cut_path import CutPath
from hilctl.core.needle.model import RitzModel


@dataclass(frozen=True)
class ForceProfile:
    """Step force profile F_lc on [d_l1, d_l2] (Eq 16), depths of insertion in mm."""

    force_n: float = 0.0
    start_depth_mm: float = 0.0
    stop_depth_mm: float = 60.0

    def at(self, depth_mm: float) -> float:
        """The corrective force at insertion depth ``depth_mm``."""
        return self.force_n if self.start_depth_mm <= depth_mm <= self.stop_depth_mm else 0.0

    def mean_over(self, from_depth_mm: float, to_depth_mm: float) -> float:
        """Mean force over a step [from, to]: F_lc times the part of the step inside [d_l1, d_l2].

        Stepping with the mean keeps every step the same length and makes an insertion a
        continuous function of d_l1 and d_l2, which the planner's pattern search needs.
        """
        span = to_depth_mm - from_depth_mm
        if span <= 0.0:
            return self.at(to_depth_mm)
        overlap = min(to_depth_mm, self.stop_depth_mm) - max(from_depth_mm, self.start_depth_mm)
        return self.force_n * max(overlap, 0.0) / span

    def means_over(self, depths_mm: FloatArray) -> FloatArray:
        """:meth:`mean_over` of each step between consecutive ``depths_mm``, at once (a
        Python call per step is a large share of a model run, which a replan makes many
        of)."""
        d = np.asarray(depths_mm, dtype=np.float64)
        start, end = d[:-1], d[1:]
        span = end - start
        overlap = np.minimum(end, self.stop_depth_mm) - np.maximum(start, self.start_depth_mm)
        inside = (self.start_depth_mm <= end) & (end <= self.stop_depth_mm)
        with np.errstate(divide="ignore", invalid="ignore"):
            mean = self.force_n * np.maximum(overlap, 0.0) / span
        return np.where(span > 0.0, mean, np.where(inside, self.force_n, 0.0))


@dataclass
class Insertion:
    """Result of a quasi-static insertion: tip per depth and the final needle state."""

    depth_mm: FloatArray
    tip_deflection_mm: FloatArray
    force_n: FloatArray  # corrective force applied during the step ending at each depth
    final_g: FloatArray
    final_free_length_mm: float
    cut_path: CutPath


def depth_grid(depth_mm: float, step_mm: float) -> FloatArray:
    """Step ends of a uniform grid from 0 to ``depth_mm``, steps at most ``step_mm``."""
    n = max(1, math.ceil(depth_mm / step_mm - 1e-9))
    return np.asarray(np.linspace(0.0, depth_mm, n + 1)[1:])


def insert_from_in_parts(
    model: RitzModel,
    cut_path: CutPath,
    from_depth_mm: float,
    to_depth_mm: float,
    step_mm: float,
    profile: ForceProfile,
    at_depths_mm: FloatArray,
    steps_per_part: int,
) -> Generator[None, None, FloatArray]:
    """Continue an insertion from a measured state: the cut path so far (not modified) and
    the depth reached; its value (``yield from``) is the tip deflection at
    ``at_depths_mm`` (interpolated between steps; depths before ``from_depth_mm`` give the
    cut path's last tip).

    ``steps_per_part`` model steps at a time (0: all at once), with a yield between parts.
    Each step solves from the cut path alone, so the parts give what one run gives, bit
    for bit. A real-time replan spreads a model run over cycles this way, so that no
    cycle's frame waits behind a whole run."""
    cut = cut_path.copy()
    span = to_depth_mm - from_depth_mm
    n = max(1, math.ceil(span / step_mm - 1e-9)) if span > 0 else 0
    depths = from_depth_mm + span * np.arange(n + 1) / max(n, 1)
    forces = profile.means_over(depths)
    tips = np.empty(n + 1)
    tips[0] = cut.last[1]
    part = steps_per_part if steps_per_part > 0 else max(n, 1)
    for a in range(1, n + 1, part):
        b = min(a + part, n + 1)
        tips[a:b], _ = model.run_steps(cut, depths[a:b], forces[a - 1 : b - 1])
        if b <= n:
            yield
    return np.asarray(np.interp(at_depths_mm, depths, tips))


def insert(
    model: RitzModel,
    depth_mm: float,
    step_mm: float,
    profile: ForceProfile,
) -> Insertion:
    """Quasi-static insertion (spec §2): at each step solve for g, append the tip to the cut path.

    The force during a step is the profile's mean over it (:meth:`ForceProfile.mean_over`).
    The scheme is first order in the step: at 0.5 mm the uncorrected tip at 80 mm is 0.4 %
    below its Δd → 0 limit.
    """
    l0 = model.params.guide_to_tissue_mm
    depths = depth_grid(depth_mm, step_mm)
    cut = CutPath(l0, 0.0, capacity=depths.size + 2)
    forces = profile.means_over(np.concatenate([[0.0], depths]))
    tips, g = model.run_steps(cut, depths, forces)
    return Insertion(depths, tips, forces, g, l0 + depth_mm, cut)
