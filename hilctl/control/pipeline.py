"""The numerics of a cycle, from an FBG frame to the force reference (spec §1 steps 2–5).

In order: curvatures (:class:`~hilctl.core.fbg.CurvatureDecoder`) → tip estimate with the
measured corrective force (:class:`~hilctl.core.fbg.TipEstimator`) → the measured cut path →
δ_e and the reverse model's F* (Eq 18) → the removal rules (Eq 19) → the reference.

``[loop] strategy`` says what δ_e is:

- ``"replan"`` (the default): a shrinking-horizon MPC. Every ``replan_mm`` of depth a replan
  starts (:class:`~hilctl.control.replanner.Replanner`, on the online tissue estimate); the
  loop advances it one model run per cycle, after the cycle's command is sent. δ_e is the
  model's prediction, from the measured state, of the tip one look-ahead on under the
  replanned force, so the per-cycle reverse solve returns the replanned force by
  construction; the reference then slews at most ``force_reference_slew_n_per_s``.
- ``"paper"``: the paper's intraoperative loop. δ_e is the preoperative plan's tip one
  look-ahead on; F* is the reverse solve toward it from the measured state every cycle, and
  after the removal rules it goes to the force controller as it is. No replan, no estimate.

No I/O and no state machine here: the loop (:mod:`hilctl.control.loop`) decides when a
cycle runs and what is done with its result.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import NamedTuple

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.control.recorder import Recorder
from hilctl.control.replanner import Replanner
from hilctl.core.fbg import CurvatureDecoder, TipEstimator, checked_tip, frame_fault
from hilctl.core.needle import CutPath, ForceProfile, RitzModel, insert_from_in_parts
from hilctl.core.parts import whole
from hilctl.core.pid import ForceController
from hilctl.core.planner import Plan
from hilctl.core.reverse import RemovalRules, ReverseModel


class Reference(NamedTuple):
    """One cycle's force reference: F* as the reverse model gave it, the reference after
    the removal rules and the slew, and the removal rule that acted ("" if none)."""

    raw_force_n: float
    force_n: float
    removal: str


class Pipeline:
    """The model, the FBG decoding and the cut path of one insertion; built (and every
    compiled kernel warmed) in the loop's ``configure``."""

    def __init__(self, cfg: HilctlConfig, plan: Plan) -> None:
        self.cfg, self.plan = cfg, plan
        self.paper = cfg.loop.strategy == "paper"
        self.model = RitzModel(cfg.needle_params())
        self.reverse = ReverseModel(
            self.model, RemovalRules(cfg.plan.max_force_n, cfg.plan.force_stop_depth_mm)
        )
        self.layout = layout = cfg.fbg.layout()
        cal = cfg.fbg.calibration_per_mm
        self.decoder = CurvatureDecoder(layout, None if cal is None else np.asarray(cal))
        self.estimator = TipEstimator(
            layout,
            cfg.needle.flexural_rigidity_n_mm2,
            cfg.geometry.guide_to_tissue_mm,
            cfg.geometry.guide_to_force_mm,
        )
        self.l0 = cfg.geometry.guide_to_tissue_mm
        self.cut = CutPath(self.l0, 0.0, capacity=4096)
        self.replanner = Replanner(cfg, self.model, self.l0)
        self.replan_at = 0.0
        self._job: Iterator[None] | None = None
        #: A replan's model steps per cycle (0: a whole model run; real time sets it, see
        #: Replanner.job).
        self.replan_steps_per_cycle = 0
        self._force_ref = 0.0

    def frame_fault(self, wavelengths_nm: np.ndarray) -> str:
        """Why a frame is no control input (NaN, zero, out of band), "" if it is one."""
        return frame_fault(wavelengths_nm, self.layout, self.cfg.fbg.band_nm)

    def first_replan(self, recorder: Recorder) -> bool:
        """The replan from depth 0 (~13 model runs), run whole: before the first cycle,
        where time does not count. False (none) with the paper's strategy."""
        if self.paper:
            return False
        for _ in self.replanner.job(0.0, self.cut, recorder):
            pass
        self.replan_at = self.cfg.loop.replan_mm
        return True

    def measure(
        self, wavelengths_nm: np.ndarray, depth_mm: float, force_n: float
    ) -> tuple[str, float]:
        """A frame's check and its tip estimate: (why it is no control input, "" if it is one;
        the tip in mm, NaN for a bad frame). One compiled pass (:func:`checked_tip`) for the
        common frame; a calibrated decoder, a frame of the wrong shape and a bad frame's
        reason take the general path. A good frame extends the cut path as :meth:`tip`."""
        l = self.l0 + depth_mm
        if self.decoder.calibration is not None or wavelengths_nm.shape != self.layout.shape:
            why = self.frame_fault(wavelengths_nm)
            return (why, math.nan) if why else ("", self.tip(wavelengths_nm, depth_mm, force_n))
        weights = self.estimator.tip_weights(l)
        tip = checked_tip(wavelengths_nm, self.decoder, weights, self.cfg.fbg.band_nm, force_n)
        if tip != tip:  # NaN: a bad frame
            return self.frame_fault(wavelengths_nm) or "non-finite tip estimate", math.nan
        if l >= self.cut.last[0] + self.cfg.loop.cut_path_spacing_mm:
            self.cut.append(l, tip)
        return "", tip

    def tip(self, wavelengths_nm: np.ndarray, depth_mm: float, force_n: float) -> float:
        """The tip estimate (mm) at ``depth_mm`` with the measured force; the cut path is
        extended with it every ``cut_path_spacing_mm``."""
        kx = self.decoder.curvature_x(wavelengths_nm)
        tip = self.estimator.tip_x(self.l0 + depth_mm, kx, force_n)
        if self.l0 + depth_mm >= self.cut.last[0] + self.cfg.loop.cut_path_spacing_mm:
            self.cut.append(self.l0 + depth_mm, tip)
        return tip

    def start_replan(self, depth_mm: float, recorder: Recorder) -> bool:
        """A replan from the state at ``depth_mm`` if one is due and none is running."""
        if self.paper or self._job is not None or depth_mm < self.replan_at:
            return False
        self.replan_at = depth_mm + self.cfg.loop.replan_mm
        self._job = self.replanner.job(depth_mm, self.cut, recorder, self.replan_steps_per_cycle)
        return True

    def reference(self, depth_mm: float, elapsed_s: float) -> Reference:
        """F* toward δ_e one look-ahead on, the removal rules, then the slew."""
        lp = self.cfg.loop
        ahead = depth_mm + lp.lookahead_mm
        if self.paper:
            target = self.plan.tip_at(ahead)
            try:
                raw = self.model.reverse_to(self.l0 + ahead, self.cut, target)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                raw = math.nan
            force, removal = self.reverse.rules.apply(raw, ahead)
            self._force_ref = force
            return Reference(raw, force, removal)
        # δ_e is what the model predicts, from the measured state now, for the tip one
        # look-ahead on under the replanned force (late in the insertion the tissue holds
        # the needle and the tip hardly answers a force at c2; a δ_e taken from a path
        # planned a millimetre ago asked the reverse model for tens of newtons). The reverse
        # solve toward that δ_e, on the same system, is then the replanned force itself: the
        # forward solution (g, F) satisfies both rows of the reverse system (Φg = F_c + Ω +
        # F·q with 1ᵀg = δ_e), which has one solution (test_reverse_model_round_trip holds
        # the two models inverse to each other). So the cycle takes the replanned force as F*: the
        # replan made it, with the model, from the measured state.
        raw = self.replanner.force_n if ahead <= self.cfg.plan.force_stop_depth_mm else 0.0
        force, removal = self.reverse.rules.apply(raw, ahead)
        # The reference moves at most force_reference_slew_n_per_s (a step from −F to +F at
        # a segment of the replan made the force loop overshoot by ~20 %); a removal rule
        # acts at once.
        if removal:
            self._force_ref = force
        else:
            most = lp.force_reference_slew_n_per_s * elapsed_s
            self._force_ref += min(max(force - self._force_ref, -most), most)
        return Reference(raw, self._force_ref, removal)

    def step_replan(self) -> None:
        """One model run of the running replan, if any."""
        if self._job is not None:
            try:
                next(self._job)
            except StopIteration:
                self._job = None

    def warm_up(self, controller: ForceController) -> None:
        """Every compiled kernel of a cycle once, before the first real one: loading them
        from numba's cache takes tens of ms on first use, which in real time would be a
        silence long enough to stop the run."""
        cfg = self.cfg
        lam0 = np.asarray(self.layout.center_wavelengths_nm, dtype=np.float64)
        self.frame_fault(lam0)
        self.measure(lam0.copy(), 0.0, 0.0)
        self.measure(np.full_like(lam0, np.nan), 0.0, 0.0)
        kx = self.decoder.curvature_x(lam0)
        # The estimator's weights for every free length of the insertion, computed now
        # rather than during it, where each would cost a cycle a solve.
        depth = cfg.insertion.depth_mm + cfg.loop.depth_margin_mm
        for d in np.arange(0.0, depth + 0.2, 0.2):
            self.estimator.tip_x(self.l0 + d, kx, 0.0)
        self.model.reverse_to(self.l0 + 1.0, self.cut, 0.0)
        stop = cfg.plan.force_stop_depth_mm
        whole(
            insert_from_in_parts(
                self.model, self.cut, 0.0, 1.0, 0.5, ForceProfile(0.0, 0.0, stop), lam0[0], 0
            )
        )
        controller.update(0.0, 0.0)
