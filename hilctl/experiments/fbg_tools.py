"""The ``hilctl fbg`` commands: decode recorded frames, record from a live adapter, calibrate.

The numerical work is in :mod:`hilctl.core.fbg` and :mod:`hilctl.core.frames`; this module
reads and writes the files.
"""

from __future__ import annotations

import time
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.config import HilctlConfig
from hilctl.core.fbg import CurvatureDecoder, TipEstimator, frame_fault, frame_faults
from hilctl.core.frames import SerialStreamDecoder, WavelengthFrame, encode_serial
from hilctl.errors import ConfigError, DeviceLostError, HilctlError, LinkTimeoutError
from hilctl.io.demodulators import make_demodulator


def _read_frames(path: str | Path) -> tuple[list[WavelengthFrame], SerialStreamDecoder]:
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise HilctlError(f"{p}: cannot read: {err.strerror or err}") from None
    decoder = SerialStreamDecoder()
    return decoder.feed(data), decoder


def decoder_for(cfg: HilctlConfig) -> CurvatureDecoder:
    cal = cfg.fbg.calibration_per_mm
    return CurvatureDecoder(cfg.fbg.layout(), None if cal is None else np.asarray(cal))


def estimator_for(cfg: HilctlConfig) -> TipEstimator:
    return TipEstimator(
        cfg.fbg.layout(),
        cfg.needle.flexural_rigidity_n_mm2,
        cfg.geometry.guide_to_tissue_mm,
        cfg.geometry.guide_to_force_mm,
    )


def decode_file(
    cfg: HilctlConfig, path: str | Path, depth_mm: float, force_n: float = 0.0
) -> dict[str, Any]:
    """Tip deflection of every good frame in a recording at one depth and force."""
    if not 0.0 <= depth_mm <= cfg.needle.length_mm - cfg.geometry.guide_to_tissue_mm:
        raise ConfigError(f"--depth-mm {depth_mm}: outside the needle's insertion range")
    frames, decoder = _read_frames(path)
    layout = cfg.fbg.layout()
    c = decoder.counters
    faults: dict[str, int] = {}
    fitting = [f.wavelengths_nm for f in frames if f.wavelengths_nm.shape == layout.shape]
    if len(fitting) < len(frames):
        faults["wrong channel or grating count"] = len(frames) - len(fitting)
    tips_x = tips_y = np.empty(0)
    good = np.empty((0, *layout.shape))
    if fitting:
        stack = np.stack(fitting)
        why = frame_faults(stack, layout, cfg.fbg.band_nm)
        for reason in set(why.tolist()) - {""}:
            faults[reason] = int(np.sum(why == reason))
        good = stack[why == ""]
    if len(good):
        kx, ky, _ = decoder_for(cfg).curvatures(good)
        tips_x, tips_y = estimator_for(cfg).estimate_many(
            cfg.geometry.guide_to_tissue_mm + depth_mm, kx, ky, force_n
        )
    flagged = sum(faults.values())
    return {
        "frames": c.frames + c.bad_crc + c.bad_length,
        "good_frames": len(good),
        "bad_frames": c.bad_crc + c.bad_length + flagged,
        "bad_crc": c.bad_crc,
        "bad_length": c.bad_length,
        "lost_sync": c.lost_sync,
        "skipped_bytes": c.skipped_bytes,
        "flagged": faults,
        "depth_mm": depth_mm,
        "force_n": force_n,
        "tip_deflection_mm": tips_x.tolist(),
        "tip_out_of_plane_mm": tips_y.tolist(),
        "bending_direction_deg": np.degrees(np.arctan2(tips_y, tips_x)).tolist(),
    }


def record(cfg: HilctlConfig, seconds: float, out: str | Path) -> dict[str, Any]:
    """Frames from the configured adapter for ``seconds`` into ``out`` (serial frames),
    flushed as they come: a device that vanishes leaves everything read so far on disk."""

    demod = make_demodulator(cfg)
    n = timeouts = 0
    lost = ""
    with Path(out).open("wb") as f:
        demod.open()
        try:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    frame = demod.read_frame()
                except LinkTimeoutError:
                    timeouts += 1
                    continue
                except DeviceLostError as err:
                    lost = str(err)
                    break
                f.write(encode_serial(frame))
                f.flush()
                n += 1
        finally:
            demod.close()
    c = demod.counters
    return {
        "frames": n,
        "timeouts": timeouts,
        "bad_crc": c.bad_crc,
        "bad_length": c.bad_length,
        "lost_sync": c.lost_sync,
        "device_lost": lost,
        "out": str(out),
    }


def calibrate(
    cfg: HilctlConfig,
    rest: str | Path,
    curved: list[tuple[str, float, float]],
    needle_id: str = "",
) -> dict[str, Any]:
    """λ₀ per grating from frames at rest; with frames at known curvatures (κₓ, κ_y, 1/mm,
    the same at every grating), also a per-grating matrix from centred strains to κ. Says
    when, and for which needle (``needle_id``, else the config's), so that ``hilctl doctor``
    can tell a calibration of another needle."""
    layout = cfg.fbg.layout()
    frames, _ = _read_frames(rest)
    good = [
        f.wavelengths_nm
        for f in frames
        if not frame_fault(f.wavelengths_nm, layout, cfg.fbg.band_nm)
    ]
    if not good:
        raise HilctlError(f"{rest}: no good frame to calibrate from")
    lam0 = np.mean(np.stack(good), axis=0)
    out: dict[str, Any] = {
        "calibration_needle_id": needle_id or cfg.fbg.needle_id,
        "calibrated_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "rest_frames": len(good),
        "center_wavelengths_nm": lam0.tolist(),
        "rest_noise_pm": float(np.std(np.stack(good), axis=0).mean() * 1e3),
    }
    if curved:
        dec = CurvatureDecoder(replace(layout, center_wavelengths_nm=lam0))
        strains, targets = [], []
        for path, kx, ky in [(str(rest), 0.0, 0.0), *curved]:
            fr, _ = _read_frames(path)
            wl = np.mean(np.stack([f.wavelengths_nm for f in fr]), axis=0)
            eps = dec.strains(wl)
            strains.append(eps - eps.mean(axis=0, keepdims=True))
            targets.append((kx, ky))
        e = np.stack(strains)  # (sets, C, G)
        k = np.asarray(targets)  # (sets, 2)
        if np.linalg.matrix_rank(k) < 2:
            raise HilctlError("calibration needs curvature sets in two independent directions")
        cal = np.stack([k.T @ np.linalg.pinv(e[:, :, g].T) for g in range(e.shape[2])])
        out["calibration_per_mm"] = cal.tolist()
    return out
