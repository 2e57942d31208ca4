"""The plant's needle differentiated with respect to force inputs: what the oracle
(:mod:`hilctl.experiments.oracle`) linearises the true plant with.

A :class:`PlantTangent` rides along one :class:`~firmware_sim.plant.EndEffectorPlant` run
(the reference) and carries, for each of R force inputs (columns), the derivative of
everything the needle remembers: the cut path, a relaxing tissue's dashpots, the current
step's unloaded solution. The input, each tick, is the derivative of what the drive is
asked for (:meth:`PlantTangent.command`); the tangent's own drive (dead time and lag, as
the plant's) makes the force's derivative from it, with the needle's own answer at c2;
the outputs are the derivatives of the tip now and of every cut-path point. Each solve of
the plant is solved once more with R right-hand sides
(:meth:`~firmware_sim.needle_fe.FENeedle.solve_tangent`).

For a linear-elastic tissue, relaxing or not, the needle is linear in the force and the
derivative is exact. A stiffening tissue's secant stiffness is held at the reference's
(its change with δ is left out): the derivative is then that of the needle with the
reference's stiffness, which the oracle's successive linearisation corrects by running
the plant itself again.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from firmware_sim.needle_fe import deflection_columns

if TYPE_CHECKING:
    from firmware_sim.plant import EndEffectorPlant

FloatArray = NDArray[np.float64]


class PlantTangent:
    def __init__(self, plant: EndEffectorPlant, columns: int) -> None:
        """Attach to ``plant`` (before its first tick), for ``columns`` inputs."""
        if plant.time_s:
            raise ValueError("a tangent starts with the plant's run")
        r = columns
        self.columns = r
        d = plant.p.drive
        n_delay = max(0, round(d.dead_time_ms * d.tick_hz / 1000.0))
        self._delay = [np.zeros(r) for _ in range(n_delay)]
        self._lag = d.dt_s / (d.time_constant_ms / 1000.0)
        self._setpoint = np.zeros(r)
        self._position = np.zeros(r)
        self._i_c2 = int(np.argmin(np.abs(plant._base.z_mm - plant.p.guide_to_force_mm)))
        #: Columns 0 … active − 1 have had an input; the rest are still zero everywhere, and
        #: the solves leave them out (inputs come in column order, as a profile's knots).
        self.active = 0
        self.cut_du = np.zeros((len(plant.needle.cut_z), r))  # the cut path's points
        self._creep = np.zeros_like(self.cut_du)  # a relaxing tissue's dashpots ε
        self._force_now = np.zeros(r)
        self._force_sum = np.zeros(r)
        self._force_ticks = 0
        self._step_force = np.zeros(r)
        n = plant._base.z_mm.size
        self._w = np.zeros((n, r))  # the current step's unloaded solution
        self._theta = np.zeros((n, r))
        plant.tangent = self

    def tip(self, plant: EndEffectorPlant) -> FloatArray:
        """d(tip now)/d(inputs), as :meth:`EndEffectorPlant.true_tip_mm` (base + F·unit)."""
        return self._w[-1] + self._force_now * plant._tip_unit

    def command(self, plant: EndEffectorPlant, force: FloatArray | None) -> None:
        """This tick's setpoint, before the plant's tick: ``force`` (columns), the
        derivative of the force the setpoint is made for by inverting the contact for the
        needle as it is (x = F·(1 + k_c·C)/k_c + w(c2)); None: a setpoint that does not
        change with the inputs (zero). Not called: the setpoint moves with the last one
        (a ramp from it)."""
        if force is None:
            self._setpoint = np.zeros(self.columns)
            return
        nonzero = np.flatnonzero(force)
        if nonzero.size:
            self.active = max(self.active, int(nonzero[-1]) + 1)
        kc = plant.p.drive.contact_stiffness_n_per_mm
        series = 1.0 + kc * plant._c2_unit
        self._setpoint = force * series / kc + self._w[self._i_c2]

    # ------------------------------------------------------------- the plant's hooks
    def forced(self, plant: EndEffectorPlant) -> None:
        """The drive has made this tick's force: its derivative, by the drive's law."""
        p = plant.p.drive
        if self._delay:
            delayed = self._delay.pop(0)
            self._delay.append(self._setpoint)
        else:
            delayed = self._setpoint
        self._position = self._position + self._lag * (delayed - self._position)
        kc = p.contact_stiffness_n_per_mm
        series = 1.0 + kc * plant._c2_unit
        if p.force_limit_n and abs(plant.force_n) >= p.force_limit_n:
            self._force_now = np.zeros(self.columns)  # saturated: the pusher stops there
            self._position = self._w[self._i_c2] + 0.0
        else:
            self._force_now = kc * (self._position - self._w[self._i_c2]) / series
        self._force_sum += self._force_now
        self._force_ticks += 1

    def recorded(self, plant: EndEffectorPlant) -> None:
        """An FE step ends: its tip (at the step's mean force) joins the cut path."""
        self._step_force = self._force_sum / max(self._force_ticks, 1)
        self._force_sum = np.zeros(self.columns)
        self._force_ticks = 0
        tip = self._w[-1] + self._step_force * plant._tip_unit
        self.cut_du = np.vstack([self.cut_du, tip])
        self._creep = np.vstack([self._creep, np.zeros(self.columns)])

    def settled(self, plant: EndEffectorPlant, dt_s: float, step: bool) -> None:
        """The tissue settles with the needle as it is (base + F·unit) for ``dt_s``."""
        law = plant.p.law
        if not law.relaxation_fraction:
            return  # a stiffening tissue's secant is held (the module's docstring)
        a = self.active
        if not a:
            return
        force = (self._step_force if step else self._force_now)[:a]
        w = self._w[:, :a] + force * plant._unit.w_mm[:, None]
        theta = self._theta[:, :a] + force * plant._unit.theta[:, None]
        cut_z = np.asarray(plant.needle.cut_z)
        delta = deflection_columns(plant._base.z_mm, w, theta, cut_z) - self.cut_du[:, :a]
        kept = math.exp(-dt_s / law.relaxation_time_s)
        self._creep[:, :a] = delta + (self._creep[:, :a] - delta) * kept

    def solved(self, plant: EndEffectorPlant) -> None:
        """The plant has solved a new step's pair: the unloaded solution's derivative."""
        z = plant._base.z_mm
        self._i_c2 = int(np.argmin(np.abs(z - plant.p.guide_to_force_mm)))
        self._w = np.zeros((z.size, self.columns))
        self._theta = np.zeros_like(self._w)
        a = self.active
        if not a:
            return
        f = plant.p.law.relaxation_fraction
        du = self.cut_du[:, :a]
        rest = du + f * self._creep[:, :a] if f else du
        l = plant.p.guide_to_tissue_mm + plant._next_step_mm
        _, self._w[:, :a], self._theta[:, :a] = plant.needle.solve_tangent(l, rest, du[-1])
