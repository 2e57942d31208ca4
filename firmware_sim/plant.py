"""The end effector as one numerical plant (spec §3): insertion stage, corrective-force drive,
the FE needle in the scenario's true tissue, and the FBG demodulator emulator. No I/O.

One :meth:`EndEffectorPlant.tick` is 1 ms. The FE needle is re-solved each ``fe_step_mm`` of
depth with the mean corrective force of the ticks in that step (which is what cut the path);
between steps the needle is linear in the corrective force, so each step solves for F = 0
and F = 1 and every tick superposes them, including the drive's contact at c2.

With a tissue law that is not linear elastic (:class:`~firmware_sim.needle_fe.TissueLaw`)
the tissue's state is settled at each step, and a relaxing tissue is re-solved every
``RELAX_SOLVE_S`` of time as well, so that it relaxes while the stage stands still.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numba
import numpy as np

from firmware_sim.drive import DriveParams, LinearDrive
from firmware_sim.fbg_emulator import EmulatorParams, FbgEmulator, FbgErrors, NeedleFbg
from firmware_sim.needle_fe import FENeedle, FESolution, LayeredTissue, TissueLaw
from hilctl.core.fbg import FbgLayout
from hilctl.core.frames import WavelengthFrame

if TYPE_CHECKING:
    from firmware_sim.tangent import PlantTangent


@dataclass(frozen=True)
class PlantParams:
    """The scenario's truth (``[plant]`` and friends)."""

    flexural_rigidity_n_mm2: float
    guide_to_tissue_mm: float
    guide_to_force_mm: float
    tissue: LayeredTissue
    cutting_force_n: float
    cutting_force_variation: float = 0.1  # relative amplitude along depth
    cutting_force_noise_n: float = 0.01  # per FE step
    max_depth_mm: float = 160.0
    fe_step_mm: float = 0.25
    tick_s: float = 0.001
    drive: DriveParams = field(default_factory=DriveParams)
    fbg: EmulatorParams = field(default_factory=EmulatorParams)
    law: TissueLaw = field(default_factory=TissueLaw)
    axial_friction_n_per_mm: float = 0.0
    axial_rigidity_n: float = 1.4e5  # E·A of the needle's tube
    fbg_errors: FbgErrors = field(default_factory=FbgErrors)


#: A relaxing tissue is re-solved at least this often (s), the stage moving or not.
RELAX_SOLVE_S = 0.02


class EndEffectorPlant:
    def __init__(
        self, params: PlantParams, layout: FbgLayout, seed: int = 0, needle_seed: int | None = None
    ) -> None:
        """``seed`` draws this track (the bevel force, noise); ``needle_seed`` (default
        ``seed``) draws the needle as built, which a fresh track on the same needle keeps."""
        self.p = params
        self.rng = np.random.default_rng(seed)
        self.layout = layout
        self.drive = LinearDrive(params.drive, seed=seed + 1)
        needle_seed = seed if needle_seed is None else needle_seed
        self.needle_fbg = NeedleFbg.draw(layout, params.fbg_errors, needle_seed)
        self.fbg = FbgEmulator(layout, params.fbg, seed=seed + 2, needle=self.needle_fbg)
        self.needle = FENeedle(
            params.flexural_rigidity_n_mm2,
            params.guide_to_tissue_mm,
            params.guide_to_force_mm,
            params.tissue,
            extra_nodes_mm=params.tissue.boundaries_mm(),
            law=params.law,
        )
        self._positions = self.needle_fbg.positions_from_tip_mm.copy()
        self._axial: np.ndarray | None = (
            np.zeros_like(self._positions) if params.axial_friction_n_per_mm else None
        )
        self._settled_at = 0.0
        self._z = np.zeros_like(self._positions)  # grating z, κₓ, κ_y: reused every tick
        self._kx = np.empty_like(self._positions)
        self._ky = np.zeros_like(self._positions)
        self.time_s = 0.0
        self.depth_mm = 0.0
        self.speed_mm_s = 0.0
        self.target_depth_mm = 0.0
        self.stage_enabled = False
        self.drive_setpoint_mm = 0.0
        self.force_n = 0.0
        self.load_cell_n = 0.0
        self._force_sum = 0.0
        self._force_ticks = 0
        self._next_step_mm = params.fe_step_mm
        #: The needle's derivative with respect to force inputs, carried along when set
        #: (:mod:`firmware_sim.tangent`; the oracle's linearisation). None: not carried.
        self.tangent: PlantTangent | None = None
        self._phase = self.rng.uniform(0, 2 * math.pi)
        self._base: FESolution
        self._unit: FESolution
        self._fc = 0.0
        self._kz: np.ndarray
        self._k_base: np.ndarray
        self._k_unit: np.ndarray
        self._solve_pair()
        # Load the per-tick kernels now, not on the first real-time tick.
        _curvature_at(self._z, self._kz, self._k_base, self._k_unit, 0.0, self._kx)
        _grating_curvature(
            self.free_length_mm, self._positions, self._kz, self._k_base, self._k_unit, 0.0,
            self._z, self._kx,
        )  # fmt: skip

    # ------------------------------------------------------------------ needle
    def cutting_force_n(self, depth_mm: float) -> float:
        p = self.p
        wave = 1.0 + p.cutting_force_variation * math.sin(
            2 * math.pi * depth_mm / 23.0 + self._phase
        )
        return p.cutting_force_n * wave + float(self.rng.normal(0.0, p.cutting_force_noise_n))

    def _solve_pair(self, redraw: bool = True) -> None:
        l = self.p.guide_to_tissue_mm + self._next_step_mm
        fc = self.cutting_force_n(self._next_step_mm) if redraw else self._fc
        self._fc = fc
        self._base, one = self.needle.solve_cases(l, [(0.0, fc), (1.0, fc)])
        self._unit = FESolution(one.z_mm, one.w_mm - self._base.w_mm, one.theta - self._base.theta)
        # c2 is a mesh node (FENeedle puts one there).
        i_c2 = int(np.argmin(np.abs(self._base.z_mm - self.p.guide_to_force_mm)))
        self._c2_base = float(self._base.w_mm[i_c2])
        self._c2_unit = float(self._unit.w_mm[i_c2])
        # Nodal curvature (the mean of the two elements' ends at each node), interpolated
        # linearly between nodes at every tick.
        self._kz = self._base.z_mm
        self._k_base = _nodal_curvature(self._kz, self._base.w_mm, self._base.theta)
        self._k_unit = _nodal_curvature(self._kz, self._unit.w_mm, self._unit.theta)
        self._tip_base, self._tip_unit = self._base.tip_mm, self._unit.tip_mm
        if self.tangent is not None:
            self.tangent.solved(self)

    def _advance_needle(self) -> None:
        law = self.p.law
        while self.depth_mm >= self._next_step_mm - 1e-12:
            mean_force = self._force_sum / max(self._force_ticks, 1)
            l = self.p.guide_to_tissue_mm + self._next_step_mm
            if self.tangent is not None:
                self.tangent.recorded(self)
            # The step's solution is linear in the force: no third solve.
            self.needle.record_tip(l, self._tip_base + mean_force * self._tip_unit)
            if not law.linear_elastic:
                self._settle(mean_force, step=True)
            self._force_sum, self._force_ticks = 0.0, 0
            self._next_step_mm += self.p.fe_step_mm
            self._solve_pair()
        if law.relaxation_fraction and self.time_s - self._settled_at >= RELAX_SOLVE_S:
            self._settle(self.force_n)  # the tissue relaxes while the stage stands still
            self._solve_pair(redraw=False)

    def _settle(self, force_n: float, step: bool = False) -> None:
        """The tissue's state with the needle as it is now (base + F·unit); ``step``: at the
        end of an FE step, with the step's mean force."""
        if self.tangent is not None:
            self.tangent.settled(self, self.time_s - self._settled_at, step)
        now = FESolution(
            self._base.z_mm,
            self._base.w_mm + force_n * self._unit.w_mm,
            self._base.theta + force_n * self._unit.theta,
        )
        self.needle.settle(now, self.time_s - self._settled_at)
        self._settled_at = self.time_s

    def axial_strain(self) -> np.ndarray | None:
        """The compressive strain at each grating from the friction along the inserted
        length distal to it: ε = −μ·min(p, d)/(E·A) (None: no friction)."""
        if self._axial is None:
            return None
        distal = np.minimum(self._positions, self.depth_mm)
        np.multiply(
            distal, -self.p.axial_friction_n_per_mm / self.p.axial_rigidity_n, out=self._axial
        )
        return self._axial

    @property
    def free_length_mm(self) -> float:
        return self.p.guide_to_tissue_mm + self.depth_mm

    @property
    def needle_at_c2_mm(self) -> tuple[float, float]:
        """The needle at c2 now as the drive's contact sees it, affine in the force:
        (w(c2) without force, mm; its compliance there, mm/N)."""
        return self._c2_base, self._c2_unit

    def true_tip_mm(self) -> float:
        """The needle tip now (base + force · unit at the current step's end)."""
        return self._tip_base + self.force_n * self._tip_unit

    def true_curvature(self, z_mm: np.ndarray) -> np.ndarray:
        """κ(z) now; zero behind the guide."""
        out = np.empty(np.shape(z_mm))
        _curvature_at(
            np.ravel(np.asarray(z_mm, dtype=np.float64)),
            self._kz,
            self._k_base,
            self._k_unit,
            self.force_n,
            out.reshape(-1),
        )
        return out

    # ------------------------------------------------------------------ tick
    def tick(self) -> list[WavelengthFrame]:
        """Advance 1 ms; returns the FBG frames the interrogator emits in this tick."""
        self.advance()
        _grating_curvature(
            self.free_length_mm, self._positions, self._kz, self._k_base, self._k_unit,
            self.force_n, self._z, self._kx,
        )  # fmt: skip
        return self.fbg.frames(self.time_s, self._kx, self._ky, self.axial_strain())

    def advance(self) -> None:
        """Advance 1 ms without the FBG: the stage, the drive and the needle."""
        p = self.p
        if self.stage_enabled and self.depth_mm < self.target_depth_mm:
            step = min(self.speed_mm_s * p.tick_s, self.target_depth_mm - self.depth_mm)
            self.depth_mm = min(self.depth_mm + step, p.max_depth_mm)
        # The needle at c2 affine in the force (needle_compliance_mm_per_n, needle_offset_mm).
        self.load_cell_n = self.drive.tick(
            self.drive_setpoint_mm, None, self._c2_unit, self._c2_base
        )
        self.force_n = self.drive.force_n
        if self.tangent is not None:
            self.tangent.forced(self)
        self._force_sum += self.force_n
        self._force_ticks += 1
        self._advance_needle()
        self.time_s += p.tick_s


@numba.njit(cache=True)
def _nodal_curvature(z: np.ndarray, w: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """w'' at each node from :meth:`FESolution.curvature_ends`' per-element end values, in
    one pass: the mean of the two elements' ends where two meet."""
    n = z.size
    out = np.empty(n)
    right_prev = 0.0
    for e in range(n - 1):
        h = z[e + 1] - z[e]
        chord = 6.0 * (w[e + 1] - w[e]) / h**2
        left = chord - (4.0 * theta[e] + 2.0 * theta[e + 1]) / h
        right = -chord + (2.0 * theta[e] + 4.0 * theta[e + 1]) / h
        out[e] = left if e == 0 else 0.5 * (right_prev + left)
        right_prev = right
    out[n - 1] = right_prev
    return out


@numba.njit(cache=True)
def _curvature_at(
    z: np.ndarray, kz: np.ndarray, k_base: np.ndarray, k_unit: np.ndarray, force: float,
    out: np.ndarray,
) -> None:  # fmt: skip
    """out = κ_base(z) + F·κ_unit(z), linear between nodes; zero behind the guide."""
    for i in range(z.size):
        if z[i] > 0.0:
            out[i] = np.interp(z[i], kz, k_base) + force * np.interp(z[i], kz, k_unit)
        else:
            out[i] = 0.0


@numba.njit(cache=True)
def _grating_curvature(
    free_length: float, positions: np.ndarray, kz: np.ndarray, k_base: np.ndarray,
    k_unit: np.ndarray, force: float, z: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """The gratings' z (the free length less their distance from the tip) and κ there (as
    :func:`_curvature_at`): one call per tick."""
    for i in range(positions.size):
        z[i] = free_length - positions[i]
    _curvature_at(z, kz, k_base, k_unit, force, out)
