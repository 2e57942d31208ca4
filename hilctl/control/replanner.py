"""The replan (spec §8): every ``replan_mm`` of depth, the rest of the insertion is planned
again from the measured state, after the tissue estimate is updated. The model runs are
here; the optimiser that picks the forces is pure numerics (:mod:`hilctl.core.replan`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.signal import lfilter

from hilctl.config import HilctlConfig
from hilctl.control.recorder import Recorder
from hilctl.core.identify import TissueEstimate, TissueIdentifier
from hilctl.core.needle import CutPath, ForceProfile, RitzModel, insert_from_in_parts
from hilctl.core.parts import in_cycles
from hilctl.core.replan import GoalWeights, Objective, goals, segment_edges, segment_forces


class Replanner:
    """The replanned force (``force_n``, N, until d_l2), the tissue estimate it was planned
    on, and how often it ran (``replans``) or its model failed (``failed``)."""

    def __init__(self, cfg: HilctlConfig, model: RitzModel, l0_mm: float) -> None:
        self.cfg, self.model, self.l0 = cfg, model, l0_mm
        tissue = cfg.tissue
        self.identifier = (
            TissueIdentifier(
                model, cfg.identify.settings(), tissue.stiffness_n_per_mm2, tissue.cutting_force_n
            )
            if cfg.identify.enabled
            else None
        )
        self.tissue_estimate = TissueEstimate(tissue.stiffness_n_per_mm2, tissue.cutting_force_n, 0)
        self.force_n = 0.0
        self.replans = 0
        self.failed = 0
        self.predicted_final_mm = float("nan")  # by the last replan that ran to its end
        self.predicted_at_mm = float("nan")  # the depth it ran at
        #: (depth, predicted final tip) of every replan that ran to its end: the model's
        #: error over the insertion, against the run's final tip.
        self.predictions: list[tuple[float, float]] = []
        self.bound_n = cfg.loop.replan_force_fraction * cfg.plan.max_force_n
        # The force bound's memory: rows of the recorder seen, the low-pass's state, the
        # reference's last |values| (the steadiness window), and the most the filtered force
        # has run past its reference so far (N).
        self._seen = 0
        self._lowpass: np.ndarray | None = None
        window = cfg.loop.overshoot_window_ms * cfg.drive.tick_hz / 1000.0
        self._ref_tail = np.zeros(max(0, round(window) - 1))
        self.overshoot_n = 0.0

    def force_bound(self, recorder: Recorder) -> float:
        """The bound of the next replan's forces: ±``replan_force_fraction`` F_max, less
        (``replan_bound = "overshoot"``) the most the force has run past its reference so
        far, on the force low-passed at ``overshoot_filter_hz``; never under
        ``replan_force_fraction_min`` F_max. The margin is what the controller is measured
        to need, so that the measured force, not only the reference, stays at F_max.

        Only samples count where the reference is above half the bound and has not fallen
        in magnitude for ``overshoot_window_ms``: while it falls, the force lags behind it
        (at the reference's slew, ~1 N), which is not an overshoot. Each call filters only
        the rows recorded since the last."""
        lp, f_max = self.cfg.loop, self.cfg.plan.max_force_n
        cap = lp.replan_force_fraction * f_max
        if lp.replan_bound == "fixed":
            return cap
        ref = recorder.column("force_reference_n")[self._seen :]
        force = recorder.column("force_measured_n")[self._seen :]
        if ref.size:
            self._seen += ref.size
            ok = np.isfinite(ref) & np.isfinite(force)
            ref = np.where(ok, ref, 0.0)
            force = np.where(ok, force, ref)  # a lost sample: no excess, the filter held
            tick_hz = self.cfg.drive.tick_hz
            a = 1.0 - math.exp(-2.0 * math.pi * lp.overshoot_filter_hz / tick_hz)
            if self._lowpass is None:
                self._lowpass = np.array([(1.0 - a) * force[0]])  # starts at the first sample
            force, self._lowpass = lfilter([a], [1.0, a - 1.0], force, zi=self._lowpass)
            # |ref| over the window before each new sample (zeros before the run).
            mag = np.concatenate([self._ref_tail, np.abs(ref)])
            held = sliding_window_view(mag, self._ref_tail.size + 1).max(axis=1)
            self._ref_tail = mag[mag.size - self._ref_tail.size :]
            steady = np.abs(ref) >= held  # not below any |ref| of the last window
            past = np.sign(ref) * (force - ref)  # > 0: further out than asked
            count = ok & steady & (np.abs(ref) >= 0.5 * cap)
            self.overshoot_n = max(self.overshoot_n, float(past[count].max(initial=0.0)))
        return max(cap - self.overshoot_n, lp.replan_force_fraction_min * f_max)

    def job(
        self, d: float, cut_now: CutPath, recorder: Recorder, steps_per_part: int = 0
    ) -> Iterator[None]:
        """Replan from the state measured at depth ``d``: the force from here to d_l2,
        piecewise constant on ``replan_segment_mm`` segments, minimising the tip error at
        the remaining seeds and the final depth (the final tip weighted
        ``final_tip_weight``), plus λ‖F‖² and μ‖ΔF‖² (from one segment to the next and from
        the force applied now), within ±``replan_force_fraction`` F_max. The model is
        linear in the force: one forward run per segment and one without force give every
        profile (a small bounded least squares).

        A generator that yields after each model run: the loop advances it once per cycle
        after the cycle's command is sent, so that a replan (up to ~13 runs of ~0.1–0.7 ms)
        never delays a command. The new force applies from the cycle that finishes it.
        ``steps_per_part`` > 0 (real time): it also yields within a model run, after each
        that many model steps, so that the next cycle's frame never waits behind a whole
        run (0.3–1.1 ms here, and two to three times that in a real-time cycle); the tissue
        estimate's window then takes a cycle per model run, and the least squares one for
        its unconstrained solve and, if a bound binds, one for BVLS (each 1–3 ms in a
        real-time cycle whole). Lockstep (0) yields where it always did, so that its rows
        stay those of the code before."""
        cfg = self.cfg
        lp = cfg.loop
        self.replans += 1
        stop = cfg.plan.force_stop_depth_mm
        cut = cut_now.copy()  # the state at d; the loop's path grows meanwhile
        model = self.model
        spread = steps_per_part > 0
        if self.identifier is not None and d < stop:
            rec = recorder
            window = self.identifier.add_window(
                cut, self.l0, rec.column("depth_mm"), rec.column("force_measured_n")
            )
            est = yield from in_cycles(window, spread)
            model.set_tissue(est.stiffness_n_per_mm2, est.cutting_force_n)
            self.tissue_estimate = est
            yield
        if d >= stop:
            self.force_n = 0.0
            return
        final = cfg.insertion.depth_mm
        step = lp.replan_step_mm
        weights = GoalWeights(lp.final_tip_weight, lp.seed_weight, lp.path_weight_per_mm)
        at, w, tau = goals(
            d,
            final,
            list(cfg.seeds.depths_mm),
            step,
            weights,
            cfg.seeds.lateral_mm,
            cfg.plan.desired_offset_mm,
        )
        part = steps_per_part
        base = yield from insert_from_in_parts(
            model, cut, d, final, step, ForceProfile(0.0, d, stop), at, part
        )
        yield
        edges = segment_edges(d, stop, lp.replan_segment_mm)
        slopes = np.empty((at.size, len(edges) - 1))
        for j, (a, b) in enumerate(itertools.pairwise(edges)):
            slopes[:, j] = yield from insert_from_in_parts(
                model, cut, d, final, step, ForceProfile(1.0, a, b), at, part
            )
            slopes[:, j] -= base
            yield
        try:
            objective = Objective(
                weights=w,
                target_mm=tau,
                regularization_mm2_per_n2=lp.replan_regularization_mm2_per_n2,
                smoothing_mm2_per_n2=lp.replan_smoothing_mm2_per_n2,
                force_now_n=self.force_n,
            )
            limit = self.bound_n = self.force_bound(recorder)
            forces = yield from in_cycles(segment_forces(base, slopes, objective, limit), spread)
        except ValueError:
            # A model that has failed (a singular system): no force, as the removal rule
            # does for a non-finite F*.
            self.failed += 1
            self.force_n = 0.0
            return
        # Within ±limit exactly: a least-squares answer a rounding error past F_max would be
        # removed (zeroed) by the rules of the cycle.
        self.force_n = float(np.clip(forces[0], -limit, limit))
        # What this replan expects the final tip to be (the model's error, once it is over).
        self.predicted_final_mm = float(base[-1] + slopes[-1] @ forces)
        self.predicted_at_mm = d
        self.predictions.append((d, self.predicted_final_mm))
