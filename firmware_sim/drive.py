"""The corrective-force linear drive (spec §3), numerical part.

Command: a pusher position setpoint in mm (position mode; the DBC states the same). Chain per
1 kHz tick:

    setpoint → travel limit → dead time → first-order lag (time constant) with a speed limit
    → pusher position x_p → contact with the needle at c2 through a contact stiffness:
    F = k_c (x_p − w(c2)) → load cell: (1 + g)·F + offset + r·t + noise

with the load cell's gain error g (``load_cell_gain_error``) and drift r
(``load_cell_drift_n_per_s``), both 0 unless a scenario's [plant] sets them. A drive with a
force limit (``drive_force_limit_n``, its current limit; 0: none) stops the pusher where
the contact's force reaches it: the drive saturates.

The contact is bilateral (a fork around the needle), so the force has either sign. w(c2) is
the needle's deflection at c2, which the full plant takes from its FE needle; alone (for the
controller comparison) it is w = C·F with the needle's compliance C at c2, solved implicitly
each tick: F = k_c x_p / (1 + k_c C).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from firmware_sim.draws import Draws


@dataclass(frozen=True)
class DriveParams:
    """[drive] parameters (units in the names)."""

    time_constant_ms: float = 20.0
    dead_time_ms: float = 2.0
    max_speed_mm_s: float = 20.0
    travel_mm: float = 10.0
    contact_stiffness_n_per_mm: float = 5.0
    load_cell_noise_n: float = 0.02
    load_cell_offset_n: float = 0.05
    tick_hz: float = 1000.0
    load_cell_gain_error: float = 0.0  # the plant's truth ([plant]), not a [drive] key
    load_cell_drift_n_per_s: float = 0.0
    force_limit_n: float = 0.0  # the plant's truth ([plant] drive_force_limit_n); 0: none

    @property
    def dt_s(self) -> float:
        return 1.0 / self.tick_hz


class LinearDrive:
    """The pusher and its load cell, one :meth:`tick` per period. No I/O."""

    def __init__(self, params: DriveParams, seed: int = 0) -> None:
        self.p = params
        self.rng = np.random.default_rng(seed)
        self._noise = Draws(self.rng, "normal")
        n_delay = max(0, round(params.dead_time_ms * params.tick_hz / 1000.0))
        self._delay: deque[float] = deque([0.0] * n_delay, maxlen=n_delay or None)
        self.position_mm = 0.0
        self.force_n = 0.0
        self.ticks = 0

    def tick(
        self,
        setpoint_mm: float,
        needle_at_c2_mm: float | None = None,
        needle_compliance_mm_per_n: float = 0.0,
        needle_offset_mm: float = 0.0,
    ) -> float:
        """Advance one tick; returns the load-cell reading in N.

        The needle at c2 is either given (``needle_at_c2_mm``) or affine in the force,
        w = offset + compliance·F, solved together with the contact in closed form.
        """
        p = self.p
        sp = min(max(setpoint_mm, -p.travel_mm), p.travel_mm)
        if self._delay.maxlen:
            delayed = self._delay[0]
            self._delay.append(sp)
        else:
            delayed = sp
        dt = p.dt_s
        speed = (delayed - self.position_mm) / (p.time_constant_ms / 1000.0)
        speed = min(max(speed, -p.max_speed_mm_s), p.max_speed_mm_s)
        self.position_mm = min(max(self.position_mm + speed * dt, -p.travel_mm), p.travel_mm)
        kc = p.contact_stiffness_n_per_mm
        if needle_at_c2_mm is None:
            series = 1.0 + kc * needle_compliance_mm_per_n
            at = needle_offset_mm
            self.force_n = kc * (self.position_mm - at) / series
        else:
            series, at = 1.0, needle_at_c2_mm
            self.force_n = kc * (self.position_mm - at)
        if p.force_limit_n and abs(self.force_n) > p.force_limit_n:
            # The pusher stops where the force reaches the limit.
            self.force_n = math.copysign(p.force_limit_n, self.force_n)
            self.position_mm = at + self.force_n * series / kc
        noise = p.load_cell_noise_n * self._noise.scalar() if p.load_cell_noise_n else 0.0
        self.ticks += 1
        if p.load_cell_gain_error or p.load_cell_drift_n_per_s:
            drift = p.load_cell_drift_n_per_s * self.ticks * dt
            return (
                (1.0 + p.load_cell_gain_error) * self.force_n + p.load_cell_offset_n + drift + noise
            )
        return self.force_n + p.load_cell_offset_n + noise
