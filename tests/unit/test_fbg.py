"""FBG chain: curvature decoding, frame validation, tip accuracy against the FE needle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.needle_fe import FENeedle, LayeredTissue
from hilctl.cli import main
from hilctl.config import HilctlConfig
from hilctl.core.fbg import (
    CurvatureDecoder,
    TipEstimator,
    checked_tip,
    frame_fault,
    wavelengths_nm,
)
from hilctl.core.frames import WavelengthFrame, encode_serial
from hilctl.core.needle import ForceProfile, depth_grid

CFG = HilctlConfig()
LAYOUT = CFG.fbg.layout()
EI = CFG.needle.flexural_rigidity_n_mm2
NOMINAL = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "nominal.toml"


def test_curvatures_round_trip_without_common_mode() -> None:
    kx = np.array([1e-4, -3e-4, 2e-3, 0.0, 5e-4, -1e-3])
    ky = np.array([0.0, 1e-4, -2e-4, 3e-4, 0.0, 1e-5])
    wl = wavelengths_nm(LAYOUT, kx, ky, axial_strain=2e-4, delta_t_k=15.0)
    gx, gy, common = CurvatureDecoder(LAYOUT).curvatures(wl)
    assert gx == pytest.approx(kx, abs=1e-12)
    assert gy == pytest.approx(ky, abs=1e-12)
    assert np.all(common > 2e-4)  # axial strain plus the temperature's apparent strain


def test_frame_faults() -> None:
    wl = LAYOUT.center_wavelengths_nm.copy()
    assert frame_fault(wl, LAYOUT, 2.5) == ""
    for value, why in ((np.nan, "non-finite"), (0.0, "zero"), (1600.0, "out of band")):
        bad = wl.copy()
        bad[1, 2] = value
        assert why in frame_fault(bad, LAYOUT, 2.5)
    assert "shape" in frame_fault(wl[:2], LAYOUT, 2.5)


@settings(max_examples=200, deadline=None)
@given(
    depth=st.floats(0.0, 81.0),
    force=st.floats(-5.0, 5.0),
    shift_pm=st.floats(-3000.0, 3000.0),
    bad=st.sampled_from(["", "nan", "zero", "band"]),
    seed=st.integers(0, 2**16),
)
def test_the_compiled_check_and_tip_is_the_estimator(
    depth: float, force: float, shift_pm: float, bad: str, seed: int
) -> None:
    """checked_tip (the loop's one compiled pass) against frame_fault, curvature_x and
    tip_x (the estimator as written out): the same tip, NaN exactly for the frames that
    frame_fault refuses."""
    rng = np.random.default_rng(seed)
    dec, est = CurvatureDecoder(LAYOUT), TipEstimator(LAYOUT, EI, 40.0, 20.0)
    wl = LAYOUT.center_wavelengths_nm + rng.normal(0.0, 0.3, LAYOUT.shape) + shift_pm * 1e-3 / 10
    if bad:
        wl[rng.integers(LAYOUT.shape[0]), rng.integers(LAYOUT.shape[1])] = {
            "nan": np.nan, "zero": 0.0, "band": LAYOUT.center_wavelengths_nm[0, 0] + 9.0
        }[bad]  # fmt: skip
    tip = checked_tip(wl, dec, est.tip_weights(40.0 + depth), 2.5, force)
    if frame_fault(wl, LAYOUT, 2.5):
        assert np.isnan(tip)
    else:
        expected = est.tip_x(40.0 + depth, dec.curvature_x(wl), force)
        assert tip == pytest.approx(expected, rel=1e-12, abs=1e-12)


def _fe_cases(noise_pm: float, delta_t_k: float, seed: int = 0) -> np.ndarray:
    """Tip error (estimate − FE truth) over depths 10–80 mm, forces 0–±4 N, K 0.02–0.17."""
    rng = np.random.default_rng(seed)
    dec, est = CurvatureDecoder(LAYOUT), TipEstimator(LAYOUT, EI, 40.0, 20.0)
    pos = np.asarray(LAYOUT.grating_positions_from_tip_mm)
    errors = []
    for k in (0.02, 0.05, 0.1, 0.17):
        for force in (0.0, -2.0, -4.0, 2.0, 4.0):
            fe = FENeedle(EI, 40.0, 20.0, LayeredTissue.homogeneous(40.0, k))
            profile, prev = ForceProfile(force, 5.0, 60.0), 0.0
            for d in depth_grid(80.0, 0.5):
                fe.step(40.0 + d, profile.mean_over(prev, d), 0.3)
                prev = d
                if d >= 10.0 and abs(d % 10.0) < 1e-9:
                    z = 40.0 + d - pos
                    sol = fe.solution
                    assert sol is not None
                    kx = np.where(z > 0, sol.curvature(np.clip(z, 0.0, None)), 0.0)
                    wl = wavelengths_nm(LAYOUT, kx, np.zeros_like(kx), 1e-5, delta_t_k)
                    wl = wl + rng.normal(0.0, noise_pm * 1e-3, wl.shape)
                    gx, gy, _ = dec.curvatures(wl)
                    tip = est.estimate(40.0 + d, gx, gy, profile.at(d))
                    errors.append(tip.tip_x_mm - sol.tip_mm)
    return np.asarray(errors)


def test_tip_accuracy_against_finite_elements() -> None:
    """Issue targets: RMS ≤ 0.2 mm noise-free, ≤ 0.3 mm with 1 pm noise and a 15 K step."""
    clean = _fe_cases(0.0, 0.0)
    noisy = _fe_cases(1.0, 15.0)
    assert clean.size == 160
    assert np.sqrt(np.mean(clean**2)) <= 0.2
    assert np.sqrt(np.mean(noisy**2)) <= 0.3


def test_bending_direction_out_of_plane() -> None:
    """A needle bent in a plane at 30° from x: both tips and the direction come back."""
    est = TipEstimator(LAYOUT, EI, 40.0, 20.0)
    fe = FENeedle(EI, 40.0, 20.0, LayeredTissue.homogeneous(40.0, 0.05))
    for d in depth_grid(60.0, 0.5):
        fe.step(40.0 + d, 0.0, 0.3)
    sol = fe.solution
    assert sol is not None
    z = 100.0 - np.asarray(LAYOUT.grating_positions_from_tip_mm)
    k = np.where(z > 0, sol.curvature(np.clip(z, 0.0, None)), 0.0)
    c, s = np.cos(np.radians(30.0)), np.sin(np.radians(30.0))
    gx, gy, _ = CurvatureDecoder(LAYOUT).curvatures(wavelengths_nm(LAYOUT, c * k, s * k))
    tip = est.estimate(100.0, gx, gy, 0.0)
    assert tip.bending_direction_deg == pytest.approx(30.0, abs=0.5)
    assert np.hypot(tip.tip_x_mm, tip.tip_y_mm) == pytest.approx(sol.tip_mm, abs=0.1)


def _write_frames(path: Path, wls: list[np.ndarray], garbage: bytes = b"") -> None:
    blob = b"".join(
        garbage + encode_serial(WavelengthFrame(i, i * 1_000_000, w)) for i, w in enumerate(wls)
    )
    path.write_bytes(blob)


def test_fbg_decode_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    kx = np.full(6, 2e-4)
    good = wavelengths_nm(LAYOUT, kx, np.zeros(6), 0.0, 15.0)
    nan = good.copy()
    nan[0, 0] = np.nan  # encoded as 0 fm: a zero wavelength, flagged
    frames = tmp_path / "frames.bin"
    _write_frames(frames, [good, good, nan, good], garbage=b"\x00\xaa")
    data = bytearray(frames.read_bytes())
    data[-5] ^= 0x55  # corrupt the last frame's payload
    frames.write_bytes(bytes(data))
    assert (
        main(["fbg", "decode", str(frames), "--config", str(NOMINAL), "--depth-mm", "60", "--json"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["frames"] == 4 and out["bad_frames"] == 2
    assert out["bad_crc"] == 1 and out["flagged"] == {"zero wavelength": 1}
    assert len(out["tip_deflection_mm"]) == 2
    assert out["tip_deflection_mm"][0] == pytest.approx(out["tip_deflection_mm"][1])


def test_fbg_decode_missing_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["fbg", "decode", "/nonexistent.bin", "--config", str(NOMINAL), "--depth-mm", "10"])
        == 2
    )
    assert capsys.readouterr().err.startswith("hilctl: error: /nonexistent.bin: cannot read")


def test_fbg_calibrate_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(2)
    true = LAYOUT.center_wavelengths_nm + rng.normal(0.0, 0.2, LAYOUT.center_wavelengths_nm.shape)
    from dataclasses import replace

    shifted = replace(LAYOUT, center_wavelengths_nm=true)
    zeros = np.zeros(6)
    rest = tmp_path / "rest.bin"
    _write_frames(
        rest,
        [wavelengths_nm(shifted, zeros, zeros) + rng.normal(0, 1e-3, (3, 6)) for _ in range(200)],
    )
    curved = []
    for i, (kx, ky) in enumerate(((1e-3, 0.0), (0.0, 1e-3))):
        p = tmp_path / f"c{i}.bin"
        _write_frames(p, [wavelengths_nm(shifted, np.full(6, kx), np.full(6, ky))])
        curved += ["--curved", str(p), str(kx), str(ky)]
    assert main(["fbg", "calibrate", str(rest), "--config", str(NOMINAL), *curved, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert np.asarray(out["center_wavelengths_nm"]) == pytest.approx(true, abs=3e-4)
    cal = np.asarray(out["calibration_per_mm"])
    assert cal.shape == (6, 2, 3)
    dec = CurvatureDecoder(shifted, cal)
    gx, gy, _ = dec.curvatures(wavelengths_nm(shifted, np.full(6, 5e-4), np.full(6, -2e-4)))
    # λ₀ from 200 rest frames with 1 pm noise carries ~0.1 pm: 3e-4 of these signals.
    assert gx == pytest.approx(np.full(6, 5e-4), rel=1e-3)
    assert gy == pytest.approx(np.full(6, -2e-4), rel=1e-3)
