"""The excitation of ``hilctl drive identify``: the drive's position setpoint, cycle by
cycle, with the stage still and the pusher against its contact. It takes the place of the
force controller in the control loop, so that every stop of the supervisor stays active.

Its phases, in cycles of the loop::

    rest     u = 0                        the load cell's offset
    probe    one small step               does the drive answer, and its gain
    prbs     ±A, pseudo-random holds      the dynamics (time constant, dead time)
    steps    +A held, then −A held        the static gain on both sides
    rest     u = 0                        back where it started

A is set from the probe's gain so that the force peaks at :data:`WINDOW_SHARE` of the
force window. Every change of the setpoint is a ramp at ``speed_fraction`` of the drive's
largest speed: a first-order lag driven by a ramp never moves faster than the ramp, so the
drive's speed limit, which the model has not, is never reached.

The force is watched every cycle: off the rest offset by more than the window, the
excitation ends at once (``failure`` says why) and the loop disables the drive, whatever
the drive does. A probe that moves the force by less than a tenth of what the config's gain
says is a drive that does not respond, and it ends there too.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: The share of the force window the excitation's largest force is set to.
WINDOW_SHARE = 0.6
#: The probe's force, at the config's gain, as a share of the window.
PROBE_SHARE = 0.2
#: Phase lengths (s): the rests, the probe, each held step.
REST_S, PROBE_S, STEP_S = 0.3, 0.3, 0.4
#: A probe that moves the force by less than this share of what the config's gain says is
#: a drive that does not respond.
NO_RESPONSE_SHARE = 0.1
#: The longest hold of a pseudo-random level, in bits.
MAX_HOLD_BITS = 4


@dataclass(frozen=True)
class ExcitationParams:
    """``[drive_identification]`` (hilctl/config/models.py has each key's meaning)."""

    force_window_n: float = 1.5
    duration_s: float = 4.0
    bit_ms: float = 20.0
    speed_fraction: float = 0.8
    seed: int = 7


class Phase(enum.StrEnum):
    REST = "rest"
    PROBE = "probe"
    PRBS = "prbs"
    STEPS = "steps"
    BACK = "back"
    DONE = "done"


class Excitation:
    """The identification's setpoint source, shaped as a force controller (``reset``,
    ``update``): the loop sends what it returns and records it with the force it saw."""

    name = "drive-excitation"

    def __init__(
        self,
        cfg: ExcitationParams,
        nominal_gain_n_per_mm: float,
        max_speed_mm_s: float,
        travel_mm: float,
        dt_s: float,
    ) -> None:
        self.cfg, self.dt = cfg, dt_s
        self.nominal_gain = nominal_gain_n_per_mm
        self.travel_mm = travel_mm
        self.ramp_mm = cfg.speed_fraction * max_speed_mm_s * dt_s  # per cycle
        self.probe_mm = min(PROBE_SHARE * cfg.force_window_n / nominal_gain_n_per_mm, travel_mm)
        self.reset()

    def reset(self) -> None:
        self.cycle = 0
        self.u = 0.0
        self.phase = Phase.REST
        self.failure = ""
        self.amplitude_mm = 0.0
        self.probe_gain_n_per_mm = float("nan")
        self.rest_offset_n = float("nan")
        self.force_n_max = 0.0  # the largest |F − offset| seen
        self._rest: list[float] = []
        self._probe: list[float] = []
        self._schedule: list[tuple[Phase, float, int]] = []  # (phase, target, until cycle)

    @property
    def planned_s(self) -> float:
        """How long the whole excitation takes (s) when nothing ends it early."""
        rests, probe = 2 * self._cycles(REST_S), self._cycles(PROBE_S)
        rest = self._cycles(self.cfg.duration_s) + 2 * self._cycles(STEP_S) + 1
        return (rests + probe + rest) * self.dt

    @property
    def finished(self) -> bool:
        return self.phase == Phase.DONE

    def _cycles(self, seconds: float) -> int:
        return max(1, round(seconds / self.dt))

    def _end(self, why: str = "") -> None:
        self.failure = self.failure or why
        self.phase = Phase.DONE

    def update(self, reference_n: float, measured_n: float) -> float:
        """The setpoint (mm) for this cycle; the reference is not used."""
        n_rest, n_probe = self._cycles(REST_S), self._cycles(PROBE_S)
        if self.phase == Phase.DONE:
            return self.u
        if np.isfinite(self.rest_offset_n):
            off = abs(measured_n - self.rest_offset_n)
            self.force_n_max = max(self.force_n_max, off)
            if off > self.cfg.force_window_n:
                self._end(
                    f"the force left its window: {off:.2f} N off the offset at "
                    f"{self.u:+.3f} mm (window {self.cfg.force_window_n:g} N); the drive "
                    "saturates or is not linear"
                )
                return self.u
        target = 0.0
        if self.phase == Phase.REST:
            if self.cycle >= n_rest // 3:  # past the start's settling
                self._rest.append(measured_n)
            if self.cycle + 1 >= n_rest:
                self.rest_offset_n = float(np.mean(self._rest))
                self.phase = Phase.PROBE
        elif self.phase == Phase.PROBE:
            target = self.probe_mm
            if self.cycle >= n_rest + n_probe // 2:
                self._probe.append(measured_n)
            if self.cycle + 1 >= n_rest + n_probe:
                self._after_probe()
                target = self.u
        else:
            target = self._scheduled()
        step = min(max(target - self.u, -self.ramp_mm), self.ramp_mm)
        self.u += step
        self.cycle += 1
        return self.u

    def _after_probe(self) -> None:
        """The probe's gain: a drive that does not answer ends it; otherwise the amplitude
        and the schedule of the rest."""
        change = float(np.mean(self._probe)) - self.rest_offset_n
        expected = self.probe_mm * self.nominal_gain
        self.probe_gain_n_per_mm = change / self.probe_mm
        if abs(change) < NO_RESPONSE_SHARE * expected:
            self._end(
                f"the drive did not respond: a step of {self.probe_mm:.3f} mm moved the force "
                f"by {change:+.3f} N ({expected:.2f} N expected at the config's gain)"
            )
            return
        if change < 0:
            self._end(
                f"the force fell by {-change:.3f} N when the setpoint rose by "
                f"{self.probe_mm:.3f} mm: the contact or the load cell's sign is reversed"
            )
            return
        gain = self.probe_gain_n_per_mm
        self.amplitude_mm = min(WINDOW_SHARE * self.cfg.force_window_n / gain, self.travel_mm / 2)
        self.phase = Phase.PRBS
        self._schedule = self._make_schedule(self.cycle + 1)

    def _make_schedule(self, start: int) -> list[tuple[Phase, float, int]]:
        a, rng = self.amplitude_mm, np.random.default_rng(self.cfg.seed)
        bit = self._cycles(self.cfg.bit_ms / 1000.0)
        end = start + self._cycles(self.cfg.duration_s)
        out: list[tuple[Phase, float, int]] = []
        t, level = start, a
        while t < end:
            t = min(t + bit * int(rng.integers(1, MAX_HOLD_BITS + 1)), end)
            out.append((Phase.PRBS, level, t))
            level = -level
        n_step, n_rest = self._cycles(STEP_S), self._cycles(REST_S)
        out.append((Phase.STEPS, a, t + n_step))
        out.append((Phase.STEPS, -a, t + 2 * n_step))
        out.append((Phase.BACK, 0.0, t + 2 * n_step + n_rest))
        return out

    def _scheduled(self) -> float:
        while self._schedule and self.cycle >= self._schedule[0][2]:
            self._schedule.pop(0)
        if not self._schedule:
            self._end()
            return 0.0
        self.phase, target, _ = self._schedule[0]
        return target

    def summary(self) -> dict[str, float | str]:
        """What the excitation did, for the run's figures (units in the names)."""
        return {
            "rest_offset_n": self.rest_offset_n,
            "probe_mm": self.probe_mm,
            "probe_gain_n_per_mm": self.probe_gain_n_per_mm,
            "amplitude_mm": self.amplitude_mm,
            "force_window_n": self.cfg.force_window_n,
            "force_n_max": self.force_n_max,
            "failure": self.failure,
        }
