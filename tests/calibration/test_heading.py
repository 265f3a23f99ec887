"""Tests of calibration.heading: the heading frame, tilt compensation and the azimuth analysis."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.errors import CalibrationError, NonFiniteError, ShapeError, SignalTooSmallError
from calibration.geometry import matrix_from_geometry
from calibration.heading import (
    AzimuthResult,
    analyze_azimuth,
    field_before_t,
    heading_deg,
    level_field_t,
    roll_pitch_deg,
)

EARTH_T = np.array([25e-6, 0.0, -39e-6])  # the default scenario: x north, z up
G = 9.80665
PAPER_M = matrix_from_geometry(
    [2034.9, 1956.0, 2407.0], [[178.2, 88.3, 90.5], [88.68, 178.3, 91.0], [90.3, 92.0, 2.02]]
)
OFFSET_V = np.array([0.012, -0.008, 0.020])
STAGE_DEG = np.arange(0.0, 360.0, 10.0)


def rz(angle_deg: float) -> np.ndarray:
    """Return the right-hand rotation matrix about +z."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sensor_field(stage_deg: np.ndarray, mount_deg: float = 0.0) -> np.ndarray:
    """Return the (3, K) Earth field in the frame of a sensor turned by stage + mount about +z."""
    return np.stack([rz(a + mount_deg).T @ EARTH_T for a in stage_deg], axis=1)


def test_heading_is_clockwise_from_north_and_falls_as_the_stage_turns() -> None:
    # Stage 0: x points north -> 0. Stage +90 (counter-clockwise from above): x points west,
    # compass 270. Stage -90: x points east, 90.
    assert float(heading_deg(sensor_field(np.array([0.0]))[:, 0])) == pytest.approx(0.0)
    assert float(heading_deg(rz(90.0).T @ EARTH_T)) == pytest.approx(270.0)
    assert float(heading_deg(rz(-90.0).T @ EARTH_T)) == pytest.approx(90.0)
    # The field along the sensor's +y (x points east, y = up cross east = north): 90.
    assert float(heading_deg(np.array([0.0, 25e-6, -39e-6]))) == pytest.approx(90.0)
    h = heading_deg(sensor_field(STAGE_DEG))
    np.testing.assert_allclose(h, (-STAGE_DEG) % 360.0, atol=1e-9)
    assert h.shape == STAGE_DEG.shape
    # The range is [0, 360): a hair west of north is just below 360, never 360 itself.
    tiny = heading_deg(np.array([[25e-6, 25e-6], [-1e-30, 1e-30], [0.0, 0.0]]))
    assert np.all((tiny >= 0.0) & (tiny < 360.0))


def test_roll_and_pitch_signs() -> None:
    for angle in (-60.0, -10.0, 5.0, 45.0):
        a = np.radians(angle)
        # Roll about x lifts the y axis: specific force (0, g sin r, g cos r).
        roll, pitch = roll_pitch_deg([0.0, G * np.sin(a), G * np.cos(a)])
        assert float(roll) == pytest.approx(angle) and float(pitch) == pytest.approx(0.0)
        # Pitch about y tips the x axis down: specific force (-g sin p, 0, g cos p).
        roll, pitch = roll_pitch_deg([-G * np.sin(a), 0.0, G * np.cos(a)])
        assert float(roll) == pytest.approx(0.0, abs=1e-12) and float(pitch) == pytest.approx(angle)
        # The same from a rotation built independently: the x axis of a sensor pitched by +p
        # has a negative z component in the lab (it points down).
        r = Rotation.from_euler("y", angle, degrees=True)
        assert np.sign(r.apply([1.0, 0.0, 0.0])[2]) == -np.sign(angle)


def test_tilt_compensated_heading_of_randomly_oriented_sensor() -> None:
    rots = Rotation.random(400, random_state=12)
    mats = rots.as_matrix()  # sensor -> lab
    x_lab = mats[:, :, 0]
    # Heading of the horizontal projection of the sensor's x axis in the north-west-up lab:
    # clockwise from north, so a component towards west (+y) lowers it.
    expected = np.degrees(np.arctan2(-x_lab[:, 1], x_lab[:, 0])) % 360.0
    keep = np.abs(x_lab[:, 2]) < 0.95  # heading defined while x is not near vertical
    b_sensor = np.einsum("kji,j->ik", mats, EARTH_T)  # R^T b for each k
    f_sensor = np.einsum("kji,j->ik", mats, np.array([0.0, 0.0, G]))
    got = heading_deg(b_sensor, f_sensor)
    diff = (got - expected + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(diff[keep]) < 1e-7)
    # Levelled field: horizontal part along the yaw, vertical part the Earth's -39 uT.
    h = level_field_t(b_sensor, f_sensor)
    np.testing.assert_allclose(h[2, keep], EARTH_T[2], atol=1e-15)
    np.testing.assert_allclose(np.hypot(h[0], h[1])[keep], EARTH_T[0], rtol=1e-9)
    # Without the accelerometer the tilted sensors' headings are wrong by degrees.
    plain = heading_deg(b_sensor)
    assert np.max(np.abs((plain - expected + 180) % 360 - 180)[keep]) > 10.0


def test_level_accelerometer_changes_nothing() -> None:
    b = sensor_field(STAGE_DEG)
    f = np.tile([[0.0], [0.0], [G]], (1, STAGE_DEG.size))
    np.testing.assert_allclose(heading_deg(b, f), heading_deg(b), atol=1e-12)


def paper_rotation(
    rng: np.random.Generator, sigma_v: float, mount_deg: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Return (before, after) fields (3, K) of the paper's sensor turned on the stage."""
    b = sensor_field(STAGE_DEG, mount_deg)
    v = PAPER_M @ b + OFFSET_V[:, None] + rng.normal(0.0, sigma_v, b.shape)
    after = np.linalg.inv(PAPER_M) @ (v - OFFSET_V[:, None])
    # Sweep sensitivities: each output's signed slope along its own axis, diag(M).
    before = field_before_t(v, OFFSET_V, np.diag(PAPER_M))
    return before, after


def test_azimuth_after_exact_calibration_is_noise_limited() -> None:
    sigma_v = 2e-6  # output noise per step, volts
    rng = np.random.default_rng(21)
    before, after = paper_rotation(rng, sigma_v)
    r = analyze_azimuth(STAGE_DEG, before, after)
    # Field noise per component after calibration: |row of A| sigma_v (A = M^-1); the heading
    # noise is that over the horizontal field, radians. With 36 steps the largest deviation from
    # the mean stays below 4.5 sigma (two-sided tail 7e-6 per step).
    sigma_b = float(np.max(np.linalg.norm(np.linalg.inv(PAPER_M), axis=1))) * sigma_v
    sigma_heading_deg = np.degrees(sigma_b / EARTH_T[0])
    assert r.heading_error_after_deg < 4.5 * sigma_heading_deg
    assert r.heading_error_after_deg > 0.0
    # |B| is constant after, up to the noise: the sample sd of 36 values of sd sigma_b stays
    # below 1.5 sigma_b (chi with 35 dof).
    assert r.field_magnitude_after_std_t < 1.5 * sigma_b
    assert r.field_magnitude_after_mean_t == pytest.approx(np.linalg.norm(EARTH_T), abs=sigma_b)
    # Before: the x-y axes are 3 deg from orthogonal and z leaks into x and y; the heading
    # error is several degrees and |B| wobbles by far more than the noise.
    assert 2.0 < r.heading_error_before_deg < 6.0
    assert r.field_magnitude_before_std_t > 100 * sigma_b
    # Polar-plot data (paper Fig. 3 b, d): the calibrated x-y points lie on a circle of the
    # horizontal field, 25 uT.
    np.testing.assert_allclose(np.hypot(*r.polar_after_t), EARTH_T[0], atol=4.5 * sigma_b)
    assert r.polar_before_t.shape == (2, STAGE_DEG.size)
    assert r.step_deg == pytest.approx(10.0)


def test_mounting_offset_is_removed() -> None:
    rng = np.random.default_rng(22)
    before, after = paper_rotation(rng, 0.0, mount_deg=7.0)
    r = analyze_azimuth(STAGE_DEG, before, after)
    # A sensor mounted 7 deg counter-clockwise reads 7 deg less: the offset is -7 = 353.
    assert r.mounting_offset_after_deg == pytest.approx(353.0, abs=1e-9)
    assert r.heading_error_after_deg < 1e-9
    np.testing.assert_allclose(r.heading_deviation_after_deg, 0.0, atol=1e-9)


def test_before_field_divides_by_the_signed_sweep_sensitivity() -> None:
    v = np.array([[0.112, 0.012], [-0.108, -0.008], [0.020, 0.120]])
    got = field_before_t(v, OFFSET_V, [-2000.0, 2000.0, 4000.0])
    np.testing.assert_allclose(got, [[-50e-6, 0.0], [-50e-6, 0.0], [0.0, 25e-6]])
    with pytest.raises(CalibrationError, match=r"output\(s\) \[2\]"):
        field_before_t(v, OFFSET_V, [-2000.0, 0.0, 4000.0])


def test_stage_turned_the_wrong_way_is_reported() -> None:
    rng = np.random.default_rng(23)
    before, after = paper_rotation(rng, 1e-6)
    with pytest.raises(CalibrationError, match="right-hand rotations"):
        analyze_azimuth(-STAGE_DEG, before, after)


def test_bad_input_raises_typed_errors() -> None:
    rng = np.random.default_rng(24)
    before, after = paper_rotation(rng, 1e-6)
    with pytest.raises(ShapeError, match="at least 3"):
        analyze_azimuth(STAGE_DEG[:2], before[:, :2], after[:, :2])
    with pytest.raises(ShapeError, match="column"):
        analyze_azimuth(STAGE_DEG[:-1], before, after)
    bad = after.copy()
    bad[1, 3] = np.nan
    with pytest.raises(NonFiniteError, match="lab y"):
        analyze_azimuth(STAGE_DEG, before, bad)
    vertical = after.copy()
    vertical[:2, 5] = 0.0
    with pytest.raises(SignalTooSmallError, match="sample 5"):
        analyze_azimuth(STAGE_DEG, before, vertical)
    with pytest.raises(SignalTooSmallError, match="specific force is zero"):
        heading_deg(after, np.zeros_like(after))
    with pytest.raises(ShapeError, match=r"\(3,\)"):
        heading_deg([1.0, 2.0])
    with pytest.raises(ShapeError, match="field_t"):
        heading_deg([[1.0, 2.0], [3.0]])


def test_result_round_trips_through_json() -> None:
    before, after = paper_rotation(np.random.default_rng(25), 1e-6)
    r = analyze_azimuth(STAGE_DEG, before, after)
    back = AzimuthResult.from_json(r.to_json())
    assert back == r
    assert back.to_dict()["schema"] == "fluxcal.azimuth/1"
    np.testing.assert_array_equal(back.polar_after_t, r.polar_after_t)
