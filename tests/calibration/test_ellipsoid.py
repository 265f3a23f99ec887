"""Ellipsoid (rotation-only) calibration, frame alignment and sphere coverage.

Synthetic data follow the virtual bench's physics (instruments/sim/bench.py): turned by
``R = Rz(angle) R_mount`` in a uniform field ``B`` the sensor outputs ``M R^T B + o``. A
1-second state mean has the 1-sigma ``S_i e_i / sqrt(2 s)`` per output (one-sided white
density e_i); the fit is linear in noise that small, so 5-sigma bounds fail by chance with
probability 6e-7 per comparison.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from calibration.coilsep import orientation_matrix
from calibration.ellipsoid import (
    EllipsoidResult,
    FrameAlignment,
    align_frame,
    ellipsoid_calibration,
    sphere_coverage,
)
from calibration.errors import CalibrationError, GeometryError, NonFiniteError, ShapeError
from calibration.geometry import axis_geometry
from instruments.sim.scenario import SensorSpec

Array = npt.NDArray[np.float64]

PAPER_M = SensorSpec().matrix_v_per_t()
OFFSET_V = np.array([1.2e-3, -0.8e-3, 0.5e-3])
E_T = np.array([36e-12, 52.5e-12, 43.2e-12])
EARTH_T = np.array([25e-6, 0.0, -39e-6])
F_T = float(np.linalg.norm(EARTH_T))


def tumble(mounts: tuple[str, ...] = ("upright", "flipped-x", "side-x")) -> Array:
    angles = np.arange(0.0, 360.0, 15.0)
    return np.array([orientation_matrix(a, m) for m in mounts for a in angles])  # type: ignore[arg-type]


def sensor_fields(rot: Array, field_t: Array = EARTH_T) -> Array:
    """Return (3, K): R_k^T B, the field each orientation sees (sensor frame = lab at 0 deg)."""
    return np.einsum("kji,j->ik", rot, field_t)


def sigma_v() -> Array:
    return np.linalg.norm(PAPER_M, axis=1) * E_T / math.sqrt(2.0)


def fibonacci(n: int) -> Array:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    r = np.sqrt(1 - z**2)
    phi = np.pi * (1 + 5**0.5) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z])


def test_noiseless_round_trip_gives_the_symmetric_factor_and_says_what_is_unknown() -> None:
    rot = tumble()
    v = PAPER_M @ sensor_fields(rot) + OFFSET_V[:, None]
    res = ellipsoid_calibration(v, F_T)
    a_true = np.linalg.inv(PAPER_M)
    a = res.transfer_matrix
    np.testing.assert_allclose(a, a.T, rtol=0, atol=1e-12 * np.max(np.abs(a)))
    assert np.all(np.linalg.eigvalsh(a) > 0)
    # Only A^T A is determined: the truth is U A for an orthogonal U.
    np.testing.assert_allclose(a.T @ a, a_true.T @ a_true, rtol=1e-9)
    u = a_true @ np.linalg.inv(a)
    np.testing.assert_allclose(u @ u.T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(res.offset_v, OFFSET_V, rtol=0, atol=1e-12)
    true = axis_geometry(PAPER_M)
    np.testing.assert_allclose(res.axes.sensitivity, true.sensitivity, rtol=1e-9)
    np.testing.assert_allclose(
        res.axes.inter_axis_angles_deg, true.inter_axis_angles_deg, rtol=0, atol=1e-8
    )
    assert res.transfer_unit == "T/V"
    assert res.magnitude_known
    assert len(res.undetermined) == 1 and "rotation" in res.undetermined[0]
    assert not res.coverage.poor


def test_without_a_magnitude_the_field_is_normalised_to_one() -> None:
    rot = tumble()
    v = PAPER_M @ sensor_fields(rot) + OFFSET_V[:, None]
    known = ellipsoid_calibration(v, F_T)
    res = ellipsoid_calibration(v)
    np.testing.assert_allclose(np.linalg.norm(res.calibrate(v), axis=0), 1.0, rtol=1e-10)
    np.testing.assert_allclose(res.transfer_matrix * F_T, known.transfer_matrix, rtol=1e-9)
    np.testing.assert_allclose(res.axes.sensitivity, known.axes.sensitivity * F_T, rtol=1e-9)
    assert res.transfer_unit == "1/V"
    assert res.axes.sensitivity_unit == "V per unit field"
    assert any("normalised to 1" in text for text in res.undetermined)


def test_align_frame_recovers_the_lab_frame_from_two_known_directions() -> None:
    rot = tumble()
    v = PAPER_M @ sensor_fields(rot) + OFFSET_V[:, None]
    res = ellipsoid_calibration(v, F_T)
    picks = [0, 30]  # upright at 0 deg and flipped at 90 deg: far from parallel
    aligned = align_frame(res.transfer_matrix, res.offset_v, v[:, picks], sensor_fields(rot[picks]))
    np.testing.assert_allclose(
        aligned.transfer_matrix, np.linalg.inv(PAPER_M), rtol=0, atol=1e-9 * 5e-4
    )
    assert not aligned.is_reflection
    # The paper's sensor has outputs 1 and 2 along -x and -y: the ellipsoid frame is turned
    # about 180 deg against the lab.
    assert aligned.rotation_angle_deg == pytest.approx(180.0, abs=1.0)
    assert aligned.residual_rms_deg < 1e-6
    assert not aligned.handedness_determined  # two directions cannot tell a mirror image
    # A mirror-image sensor (output 3 wired reversed) needs a reflection, which three
    # directions that span 3-D reveal (upright 0, flipped 90, side-x 90 deg).
    picks = [0, 30, 54]
    mirror = np.diag([1.0, 1.0, -1.0]) @ PAPER_M
    vm = mirror @ sensor_fields(rot) + OFFSET_V[:, None]
    rm = ellipsoid_calibration(vm, F_T)
    flipped = align_frame(rm.transfer_matrix, rm.offset_v, vm[:, picks], sensor_fields(rot[picks]))
    assert flipped.is_reflection and flipped.handedness_determined
    np.testing.assert_allclose(flipped.transfer_matrix, np.linalg.inv(mirror), atol=1e-9 * 5e-4)
    proper = align_frame(
        rm.transfer_matrix,
        rm.offset_v,
        vm[:, picks],
        sensor_fields(rot[picks]),
        allow_reflection=False,
    )
    assert not proper.is_reflection
    assert proper.residual_rms_deg > 1.0  # a rotation cannot match a mirror image
    with pytest.raises(GeometryError, match="nearly\\) parallel"):
        align_frame(res.transfer_matrix, res.offset_v, v[:, [0, 0]], sensor_fields(rot[[0, 0]]))
    assert FrameAlignment.from_json(aligned.to_json()) == aligned


def test_noisy_fit_is_within_its_sigma_and_the_sigma_matches_the_scatter() -> None:
    rot = tumble()
    v0 = PAPER_M @ sensor_fields(rot) + OFFSET_V[:, None]
    sig = sigma_v()
    true = axis_geometry(PAPER_M)
    n_seeds = 150
    thetas = np.empty((n_seeds, 3))
    reported = np.empty((n_seeds, 3))
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        res = ellipsoid_calibration(
            v0 + sig[:, None] * rng.standard_normal(v0.shape), F_T, sigma_v=sig
        )
        assert res.axes.inter_axis_angles_sigma_deg is not None
        assert res.axes.sensitivity_sigma is not None
        thetas[seed] = res.axes.inter_axis_angles_deg
        reported[seed] = res.axes.inter_axis_angles_sigma_deg
        if seed == 0:
            assert np.all(
                np.abs(res.axes.sensitivity - true.sensitivity) < 5 * res.axes.sensitivity_sigma
            )
            assert np.all(np.abs(thetas[0] - true.inter_axis_angles_deg) < 5 * reported[0])
    # Sample sd of 150 draws: relative 1-sigma 1 / sqrt(2 * 149) = 5.8 %; 20 % is 3.4 sigma.
    np.testing.assert_allclose(reported.mean(axis=0), thetas.std(axis=0, ddof=1), rtol=0.2)


def test_sphere_coverage_measures() -> None:
    iso = sphere_coverage(fibonacci(500))
    assert iso.cells_hit == iso.n_cells == 20
    assert iso.max_gap_deg < 10.0
    np.testing.assert_allclose(iso.scatter_eigenvalues, 1 / 3, atol=0.01)
    assert not iso.poor
    up = fibonacci(500)
    up = up[:, up[2] > 0]
    hemi = sphere_coverage(up)
    assert 85.0 < hemi.max_gap_deg < 95.0  # the south pole is 90 deg from the equator
    assert hemi.poor and "coverage is poor" in hemi.message
    phi = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    circle = sphere_coverage(np.stack([np.cos(phi), np.sin(phi), 0 * phi]))
    assert circle.scatter_eigenvalues[0] < 1e-12
    assert circle.poor
    with_zeros = sphere_coverage(np.hstack([fibonacci(50), np.zeros((3, 5))]))
    assert with_zeros.n_directions == 50
    with pytest.raises(GeometryError, match="no nonzero field direction"):
        sphere_coverage(np.zeros((3, 4)))


def test_poor_coverage_and_bad_input_are_refused() -> None:
    one_turn = PAPER_M @ sensor_fields(tumble(("upright",))) + OFFSET_V[:, None]
    with pytest.raises(GeometryError, match="icosahedral cells"):
        ellipsoid_calibration(one_turn)
    rng = np.random.default_rng(1)
    u = fibonacci(300)
    u = u[:, u[2] > -0.2]  # everything but a 78-deg cap round the south pole
    gap = PAPER_M @ (F_T * u) + OFFSET_V[:, None] + 1e-7 * rng.standard_normal(u.shape)
    with pytest.raises(GeometryError, match=r"refused.*coverage is poor"):
        ellipsoid_calibration(gap)
    v = PAPER_M @ sensor_fields(tumble()) + OFFSET_V[:, None]
    with pytest.raises(ShapeError, match="at least 12"):
        ellipsoid_calibration(v[:, :10])
    with pytest.raises(CalibrationError, match="must be > 0 T"):
        ellipsoid_calibration(v, 0.0)
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(NonFiniteError, match="output 1"):
        ellipsoid_calibration(bad)


def test_result_round_trips_through_json() -> None:
    rot = tumble()
    rng = np.random.default_rng(4)
    v = (
        PAPER_M @ sensor_fields(rot)
        + OFFSET_V[:, None]
        + 1e-7 * rng.standard_normal((3, rot.shape[0]))
    )
    res = ellipsoid_calibration(v)
    assert res.noise_source == "residuals"
    back = EllipsoidResult.from_json(res.to_json())
    assert back == res
    assert back.undetermined == res.undetermined
