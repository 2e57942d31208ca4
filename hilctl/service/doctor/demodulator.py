"""The doctor's demodulator checks, from :data:`READ_S` of its frames: it is reachable, its
frame rate is the configured one, every grating's peak is inside its band, and the tip of
the needle at rest (straight, no force) is within :data:`TIP_AT_REST_MM` of zero."""

from __future__ import annotations

import time
import warnings

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.core.fbg import frame_faults
from hilctl.core.frames import WavelengthFrame
from hilctl.errors import DeviceLostError, LinkTimeoutError
from hilctl.experiments.fbg_tools import decoder_for, estimator_for
from hilctl.io.demodulators import make_demodulator
from hilctl.service.doctor.checks import Check

#: How long the doctor reads (s); the share the frame rate may be off the configured one;
#: the share of frames in which a grating must show its peak in band.
READ_S, RATE_TOLERANCE, IN_BAND_SHARE = 1.0, 0.1, 0.99
#: How far from zero the tip of the needle at rest may be estimated (mm). A needle resting
#: on the tissue's surface carries its bevel's contact force (firmware_sim's: 0.2 mm); a λ0
#: off by the tens of pm a wrong calibration gives is millimetres.
TIP_AT_REST_MM = 0.5


def demodulator_checks(cfg: HilctlConfig, depth_mm: float = 0.0) -> list[Check]:
    d = cfg.demodulator
    where = {"serial": d.port, "hyperion": f"{d.host}:{d.tcp_port}", "replay": d.replay_path}
    name = f"demodulator ({d.kind} {where[d.kind]})"
    demod = make_demodulator(cfg)
    try:
        demod.open()
    except DeviceLostError as err:
        return [
            Check(name, False, f"unreachable: {err}", "is it on, and is [demodulator] its address?")
        ]
    frames: list[WavelengthFrame] = []
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < READ_S:
            try:
                frames.append(demod.read_frame(0.1))
            except LinkTimeoutError:
                continue
    except DeviceLostError as err:
        return [Check(name, False, f"lost while read: {err}", "check its cable and power")]
    finally:
        demod.close()
    elapsed = time.monotonic() - t0
    if not frames:
        return [
            Check(
                name,
                False,
                f"reachable, but no frame in {READ_S:g} s",
                "is it acquiring (its channels enabled, streaming on)?",
            )
        ]
    rate = len(frames) / elapsed
    want = d.frame_rate_hz
    checks = [
        Check(name, True, f"{len(frames)} frames in {elapsed:.2f} s"),
        Check(
            "demodulator frame rate",
            abs(rate - want) <= RATE_TOLERANCE * want,
            f"{rate:.0f} frames/s ([demodulator] frame_rate_hz {want:g})",
            "set the demodulator's acquisition rate to frame_rate_hz",
        ),
    ]
    return checks + _gratings(cfg, frames, depth_mm)


def _gratings(cfg: HilctlConfig, frames: list[WavelengthFrame], depth_mm: float) -> list[Check]:
    layout = cfg.fbg.layout()
    shaped = [f.wavelengths_nm for f in frames if f.wavelengths_nm.shape == layout.shape]
    if not shaped:
        got = frames[0].wavelengths_nm.shape
        return [
            Check(
                "FBG gratings",
                False,
                f"frames of {got[0]} fibres × {got[1]} gratings, "
                f"the config's: {layout.shape[0]} × {layout.shape[1]}",
                "check [fbg] and the demodulator's channels",
            )
        ]
    wl = np.stack(shaped)
    center = layout.center_wavelengths_nm
    band = cfg.fbg.band_nm
    in_band = np.abs(np.nan_to_num(wl - center, nan=np.inf)) <= band
    share = in_band.mean(axis=0)  # (fibres, gratings)
    out_of_band = [
        f"fibre {c + 1} grating {g + 1} (λ0 {center[c, g]:.3f} nm): "
        + (
            f"median {np.nanmedian(wl[:, c, g]):.3f} nm"
            if np.isfinite(wl[:, c, g]).any()
            else "no peak"
        )
        for c, g in zip(*np.nonzero(share < IN_BAND_SHARE), strict=True)
    ]
    with warnings.catch_warnings():  # a grating with no peak in band: NaN, said below
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(np.where(in_band, wl, np.nan), axis=0)
    for c in range(center.shape[0]):  # a λ0 off by more than the spacing finds a neighbour's
        for g in range(center.shape[1] - 1):
            if np.isfinite(median[c, g]) and median[c, g] == median[c, g + 1]:
                out_of_band.append(f"fibre {c + 1} gratings {g + 1} and {g + 2}: one peak")
    checks = [
        Check(
            "FBG gratings",
            not out_of_band,
            f"every one of {center.size} within ±{band:g} nm of its λ0"
            if not out_of_band
            else f"out of ±{band:g} nm: " + "; ".join(out_of_band),
            "the needle is not the one [fbg] describes, or the fibre is strained: recalibrate "
            "(hilctl fbg calibrate) or check the connectors",
        )
    ]
    good = wl[frame_faults(wl, layout, band) == ""]
    if not len(good):
        return checks
    kx, ky, _ = decoder_for(cfg).curvatures(good)
    free_mm = cfg.geometry.guide_to_tissue_mm + depth_mm
    tip_x, tip_y = estimator_for(cfg).estimate_many(free_mm, kx, ky, 0.0)
    tip = float(np.hypot(np.mean(tip_x), np.mean(tip_y)))
    checks.append(
        Check(
            "tip at rest",
            tip <= TIP_AT_REST_MM,
            f"{tip:.3f} mm from straight (at {depth_mm:.1f} mm of depth, {len(good)} frames; "
            f"tolerance {TIP_AT_REST_MM:g} mm)",
            "is the needle straight and free? else recalibrate λ0 at rest (hilctl fbg calibrate)",
        )
    )
    return checks
