"""The true plant driven open loop by a force profile: the oracle's one model.

The plant is firmware_sim's own (:class:`~firmware_sim.plant.EndEffectorPlant`, the
scenario's FE needle in its tissue, the bevel force the seed draws, the drive), run tick by
tick as the end effector runs it, without the FBG (which does not act on the needle). Each
tick the drive is sent the setpoint that makes the profile's force at the depth of that
tick against the needle as it is then (the contact law inverted: the oracle knows the
plant); the drive's dead time and lag then act on it as on any command. The insertion ends
as a loop's run ends: at the final depth the drive is disabled and ramps to zero, and the
run goes on for :data:`~hilctl.experiments.simulate.AFTER_STOP_TICKS` ticks.

With ``tangent=True`` the run also carries the derivative of the tips with respect to the
profile's knot forces (:class:`~firmware_sim.tangent.PlantTangent`): the force's
derivative asked for at each tick is the knots' hat functions, which the tangent's drive
delays and lags as the plant's does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from firmware_sim.config import sim_config
from firmware_sim.node import RAMP_MM_S
from firmware_sim.plant import EndEffectorPlant
from firmware_sim.scenario import plant_params
from firmware_sim.tangent import PlantTangent
from hilctl.config import HilctlConfig
from hilctl.experiments.simulate import AFTER_STOP_TICKS

FloatArray = NDArray[np.float64]

#: The DriveCommand's setpoint resolution (mm; config/can/hilctl.dbc): the replay over CAN
#: sends what this run applied.
SETPOINT_RESOLUTION_MM = 1e-5


@dataclass(frozen=True)
class Knots:
    """A force profile's knots: the force is linear between them, zero from the last
    (which is fixed at zero: the force-stop depth) on."""

    depth_mm: FloatArray  # the free knots, from 0 mm every segment up to the stop

    @classmethod
    def every(cls, segment_mm: float, stop_mm: float) -> Knots:
        n = max(1, math.ceil(stop_mm / segment_mm - 1e-9))
        return cls(np.linspace(0.0, stop_mm, n + 1)[:-1])

    @property
    def stop_mm(self) -> float:
        step = self.depth_mm[1] - self.depth_mm[0] if self.depth_mm.size > 1 else 0.0
        return float(self.depth_mm[-1] + step)

    def __len__(self) -> int:
        return int(self.depth_mm.size)

    def force_at(self, depth_mm: float | FloatArray, forces: FloatArray) -> FloatArray:
        x = np.append(self.depth_mm, self.stop_mm)
        return np.interp(depth_mm, x, np.append(forces, 0.0), right=0.0)

    def basis(self, depth_mm: FloatArray) -> FloatArray:
        """The hat functions at ``depth_mm``: depths × knots."""
        eye = np.eye(len(self))
        return np.stack([self.force_at(depth_mm, eye[j]) for j in range(len(self))], axis=1)


@dataclass
class Trajectory:
    """One open-loop run: its tips and what it sent the drive."""

    final_tip_mm: float
    seed_tips_mm: FloatArray  # the true tip as each seed depth was reached
    path_tip_mm: FloatArray  # the true tip at each tick of the insertion
    setpoint_mm: FloatArray  # each tick's drive setpoint (insertion and ramp)
    force_n: FloatArray  # each tick's drive force
    d_final: FloatArray | None = None  # d(final tip)/d(knot forces), with a tangent
    d_seeds: FloatArray | None = None  # seeds × knots


class OpenLoop:
    """The scenario's true plant for one seed, run open loop from a force profile."""

    def __init__(self, cfg: HilctlConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed
        self.params = plant_params(cfg, sim_config(cfg))
        self.layout = cfg.fbg.layout()
        ins = cfg.insertion
        self.tick_s = self.params.tick_s
        step = ins.speed_mm_s * self.tick_s
        # The depth at each tick of the insertion, as the stage makes it.
        depth, d = [], 0.0
        while d < ins.depth_mm:
            d = min(d + step, ins.depth_mm)
            depth.append(d)
        self.depth_mm = np.asarray(depth)
        self.ticks = self.depth_mm.size + self.tail_ticks

    @property
    def start_ticks(self) -> int:
        """The ticks the drive takes to reach the needle from rest at the start (its dead
        time and five time constants): the pusher starts at zero while the bevel force has
        already bent the needle at c2, so that every run, the ``none`` run's too, starts
        with that contact force whatever it asks for."""
        d = self.params.drive
        return round((d.dead_time_ms + 5.0 * d.time_constant_ms) * d.tick_hz / 1000.0)

    def profile_force_n(self, traj: Trajectory) -> FloatArray:
        """The drive's force where a profile decides it: the insertion after the start."""
        return traj.force_n[self.start_ticks : self.depth_mm.size]

    @property
    def tail_ticks(self) -> int:
        return AFTER_STOP_TICKS

    def run(
        self,
        knots: Knots | None,
        forces: FloatArray | None,
        tangent: bool = False,
        setpoints: FloatArray | None = None,
    ) -> Trajectory:
        """The run of the profile (``knots``, ``forces``); ``knots`` None: the drive held at
        zero, as a ``none`` run holds it; ``setpoints``: these, tick by tick, instead."""
        p = self.params
        plant = EndEffectorPlant(p, self.layout, seed=self.seed)
        plant.stage_enabled = True
        plant.speed_mm_s = self.cfg.insertion.speed_mm_s
        plant.target_depth_mm = self.cfg.insertion.depth_mm
        n_ins = self.depth_mm.size
        wanted = np.zeros(n_ins)
        tan = None
        if knots is not None and forces is not None:
            wanted = knots.force_at(self.depth_mm, forces)
            if tangent:
                asked = knots.basis(self.depth_mm)
                tan = PlantTangent(plant, len(knots))
        kc = p.drive.contact_stiffness_n_per_mm
        seeds = [s for s in self.cfg.seeds.depths_mm]
        seed_tips, d_seeds = [], []
        path = np.empty(n_ins)
        sent = np.empty(self.ticks)
        force = np.empty(self.ticks)
        sp = 0.0
        for k in range(self.ticks):
            if setpoints is not None:
                sp = float(setpoints[k])
            elif k < n_ins:
                if knots is not None:
                    # The contact inverted for the needle as it is: F = k_c(x − w(c2)).
                    at, c = plant.needle_at_c2_mm
                    sp = wanted[k] * (1.0 + kc * c) / kc + at
                    sp = round(sp / SETPOINT_RESOLUTION_MM) * SETPOINT_RESOLUTION_MM
                    if tan is not None:
                        tan.command(plant, asked[k])
            else:  # disabled at the final depth: the end effector's ramp to zero
                step = RAMP_MM_S * self.tick_s
                sp = 0.0 if abs(sp) <= step else sp - math.copysign(step, sp)
                if tan is not None and sp == 0.0:
                    tan.command(plant, None)
            plant.drive_setpoint_mm = sp
            plant.advance()
            sent[k], force[k] = sp, plant.force_n
            if k < n_ins:
                path[k] = plant.true_tip_mm()
            while seeds and plant.depth_mm >= seeds[0] - 1e-9:
                seeds.pop(0)
                seed_tips.append(plant.true_tip_mm())
                if tan is not None:
                    d_seeds.append(tan.tip(plant))
        traj = Trajectory(plant.true_tip_mm(), np.asarray(seed_tips), path, sent, force)
        if tan is not None:
            traj.d_final = tan.tip(plant)
            traj.d_seeds = np.asarray(d_seeds).reshape(len(seed_tips), tan.columns)
        return traj
