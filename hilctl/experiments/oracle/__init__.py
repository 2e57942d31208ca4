"""``hilctl oracle``: the best final tip reachable on a scenario's true plant for one seed.

The plant is firmware_sim's own, known in full (its FE needle and tissue laws, the bevel
force the seed draws, the drive); the profile is the corrective force against depth,
linear between knots every :data:`SEGMENT_MM`, within the loop's constraints: the force
asked for within ±F_max (the plan's; the loop bounds its reference so too), none from the
force-stop depth d_l2 on, the drive's own dead time, lag, speed and travel (the plant
applies them). The drive's force itself runs past the knots' by a few tenths of a percent
where the needle moves under the pusher (``force_max_abs_n`` says how far), as the loop's
does past its reference. :mod:`.solve` finds it; :mod:`.replay` sends
it to firmware_sim over CAN, which is how it is verified.

Two variants that are not the loop's constraints tell a reader what binds a patient:
the force limit at 1.5 × F_max, and force allowed to the full depth. They are solved only
where the oracle misses the target; where it reaches it, nothing binds, and they are it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.experiments.oracle.forward import Knots, OpenLoop, Trajectory
from hilctl.experiments.oracle.solve import TOLERANCE_MM, Solution, Weights, best_profile

#: The knots' spacing (mm).
SEGMENT_MM = 1.0
#: The force-limit variant's factor on F_max.
WIDER_LIMIT = 1.5
VARIANTS = ("force_limit_1p5x", "full_depth")


@dataclass
class Oracle:
    """One patient's physical limit (the JSON's keys, :meth:`as_dict`)."""

    cfg: HilctlConfig
    seed: int
    plant: OpenLoop
    none: Trajectory
    best: Solution
    variants: dict[str, Solution]
    wall_s: float

    @property
    def target_mm(self) -> float:
        return self.cfg.seeds.lateral_mm

    def reduction_pct(self, final_tip_mm: float) -> float:
        none = abs(self.none.final_tip_mm - self.target_mm)
        if not none:
            return math.nan
        return 100.0 * (1.0 - abs(final_tip_mm - self.target_mm) / none)

    def as_dict(self) -> dict[str, Any]:
        best = self.best
        traj = best.trajectory
        path = traj.path_tip_mm - self.cfg.plan.desired_offset_mm
        out: dict[str, Any] = {
            "seed": self.seed,
            "final_tip_oracle_mm": traj.final_tip_mm,
            "final_tip_none_mm": self.none.final_tip_mm,
            "reduction_oracle_pct": self.reduction_pct(traj.final_tip_mm),
            "path_rms_oracle_mm": float(np.sqrt(np.mean(path**2))),
            "seed_tips_oracle_mm": traj.seed_tips_mm.tolist(),
            "force_reference_tv_n": profile_tv_n(best.forces),
            "force_max_abs_n": float(np.max(np.abs(self.plant.profile_force_n(traj)))),
            "force_limit_n": self.cfg.plan.max_force_n,
            "force_stop_depth_mm": self.cfg.plan.force_stop_depth_mm,
            "profile": {
                "depth_mm": [*best.knots.depth_mm.tolist(), best.knots.stop_mm],
                "force_n": [*best.forces.tolist(), 0.0],
            },
            "rounds": best.rounds,
            "converged": best.converged,
            "variants": {
                name: {
                    "final_tip_oracle_mm": v.trajectory.final_tip_mm,
                    "reduction_oracle_pct": self.reduction_pct(v.trajectory.final_tip_mm),
                    "rounds": v.rounds,
                }
                for name, v in self.variants.items()
            }
            or {
                name: {
                    "final_tip_oracle_mm": traj.final_tip_mm,
                    "reduction_oracle_pct": self.reduction_pct(traj.final_tip_mm),
                    "rounds": 0,
                }
                for name in VARIANTS
            },
            "wall_s": self.wall_s,
        }
        return out


def profile_tv_n(forces: np.ndarray) -> float:
    """The profile's total variation Σ|ΔF| (N), from zero and back to zero."""
    return float(np.sum(np.abs(np.diff(np.concatenate([[0.0], forces, [0.0]])))))


def weights(cfg: HilctlConfig) -> Weights:
    """The loop's replan objective (``[loop]``), its per-segment force terms made per knot
    so that a profile costs what it costs the loop: λ² per newton² and segment, so a knot
    (a fifth of a 5 mm segment) a fifth of it; μ² per step, so a step spread over five
    knots' steps five times it."""
    lp = cfg.loop
    knots_per_segment = lp.replan_segment_mm / SEGMENT_MM
    return Weights(
        lp.final_tip_weight,
        lp.seed_weight,
        lp.replan_regularization_mm2_per_n2 / knots_per_segment,
        lp.replan_smoothing_mm2_per_n2 * knots_per_segment,
    )


def find_oracle(cfg: HilctlConfig, seed: int = 0, variants: bool = True) -> Oracle:
    """The oracle of ``cfg``'s plant for ``seed`` (and its variants unless told not)."""
    t0 = time.perf_counter()
    plant = OpenLoop(cfg, seed)
    none = plant.run(None, None)
    f_max = cfg.plan.max_force_n
    w = weights(cfg)
    target = cfg.seeds.lateral_mm
    knots = Knots.every(SEGMENT_MM, cfg.plan.force_stop_depth_mm)
    best = best_profile(plant, knots, f_max, target, w)
    found: dict[str, Solution] = {}
    if variants and abs(best.trajectory.final_tip_mm - target) >= TOLERANCE_MM:
        found["force_limit_1p5x"] = best_profile(plant, knots, WIDER_LIMIT * f_max, target, w, best)
        deep = Knots.every(SEGMENT_MM, cfg.insertion.depth_mm)
        found["full_depth"] = best_profile(plant, deep, f_max, target, w, best)
    return Oracle(cfg, seed, plant, none, best, found, time.perf_counter() - t0)


__all__ = ["Oracle", "find_oracle", "profile_tv_n"]
