"""Reproduce section 3.1 and Table 1 of the paper from its printed sensitivities and angles.

The paper gives (S1, S2, S3) = (2034.9, 1956, 2407) V/T and the direction angles
(178.2, 88.3, 90.5), (88.68, 178.3, 91), (90.3, 92, 2.02) deg. Building M from them (eq. 6) and
applying the definitions gives theta_12 = 93.01, theta_23 = 89.01, theta_31 = 90.26 deg. The paper
prints (theta_12, theta_23, theta_31) = (93, 90.2, 89) deg: its theta_23 and theta_31 appear
swapped. The tests below follow the definitions and prove the swap against the rounding of the
printed inputs.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt

from calibration.geometry import axis_geometry, matrix_from_geometry, virtual_axes
from calibration.solvers import paper_three_field, reversal

PAPER_S_V_PER_T = np.array([2034.9, 1956.0, 2407.0])
PAPER_ANGLES_DEG = np.array([[178.2, 88.3, 90.5], [88.68, 178.3, 91.0], [90.3, 92.0, 2.02]])
# Half a unit of the last printed digit of each angle: the rounding interval of the input.
PAPER_ANGLES_HALF_ULP_DEG = np.array([[0.05, 0.05, 0.05], [0.005, 0.05, 0.5], [0.05, 0.5, 0.005]])
PAPER_THETA_PRINTED_DEG = (93.0, 90.2, 89.0)  # as printed: (theta_12, theta_23, theta_31)


def paper_matrix() -> npt.NDArray[np.float64]:
    return matrix_from_geometry(PAPER_S_V_PER_T, PAPER_ANGLES_DEG)


def test_sensitivities_and_direction_angles_come_back() -> None:
    geo = axis_geometry(paper_matrix())
    # Row norms of S_i n_i with unit n_i are S_i up to rounding of the float arithmetic.
    np.testing.assert_allclose(geo.sensitivity, PAPER_S_V_PER_T, rtol=1e-12)
    # The printed cosines are not exactly unit (row norms 0.999985, 0.999978, 1.0000015), so the
    # normalised angles move by up to 0.044 deg (beta_2); each stays inside the rounding
    # interval of its printed value.
    assert np.all(np.abs(geo.direction_angles_deg - PAPER_ANGLES_DEG) <= PAPER_ANGLES_HALF_ULP_DEG)


def test_inter_axis_angles_follow_the_definitions() -> None:
    theta = axis_geometry(paper_matrix()).inter_axis_angles_deg
    # What eq. 5-6 and theta_ik = angle(n_i, n_k) give for the printed inputs:
    np.testing.assert_allclose(theta, [93.0110, 89.0075, 90.2592], atol=1e-3)


def _theta_bounds() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Extremes of (theta_12, theta_23, theta_31) over the rounding box of the printed angles.

    Within so small a box the thetas are linear in the angles to well below the printed digits,
    so the extremes sit at the 2^9 corners.
    """
    thetas = []
    for signs in itertools.product((-1.0, 1.0), repeat=9):
        angles = PAPER_ANGLES_DEG + np.reshape(signs, (3, 3)) * PAPER_ANGLES_HALF_ULP_DEG
        thetas.append(
            axis_geometry(matrix_from_geometry(PAPER_S_V_PER_T, angles)).inter_axis_angles_deg
        )
    arr = np.array(thetas)
    return arr.min(axis=0), arr.max(axis=0)


def test_printed_theta_23_and_theta_31_are_swapped() -> None:
    """The paper prints (93, 90.2, 89); the definitions give (93.01, 89.01, 90.26).

    Discrepancy, stated plainly: the printed theta_23 = 90.2 and theta_31 = 89 cannot come from
    the printed direction angles, whatever their rounding; swapped, both fit. We assert the
    definitions (see the test above) and here that the swap explains the printed values.
    """
    lo, hi = _theta_bounds()
    printed_12, printed_23, printed_31 = PAPER_THETA_PRINTED_DEG
    assert lo[0] - 0.5 <= printed_12 <= hi[0] + 0.5  # 93 printed to the degree: agrees
    # As printed: theta_23 = 90.2 (+/-0.05) is outside what n_2, n_3 allow, theta_31 = 89 too.
    assert printed_23 - 0.05 > hi[1]
    assert printed_31 + 0.5 < lo[2]
    # Swapped, both fit: 90.2 lies in theta_31's range, 89 (+/-0.5) overlaps theta_23's.
    assert lo[2] <= printed_23 + 0.05 and printed_23 - 0.05 <= hi[2]
    assert lo[1] <= printed_31 + 0.5 and printed_31 - 0.5 <= hi[1]


def test_max_non_orthogonality_before_calibration_is_3_deg() -> None:
    geo = axis_geometry(paper_matrix())
    # The paper: "within 3 deg before calibration". The definitions give 3.011 deg, from
    # theta_12 = 93.011: the printed 3 is that figure rounded to the degree.
    np.testing.assert_allclose(geo.max_non_orthogonality_deg, 3.011, atol=1e-3)
    assert round(geo.max_non_orthogonality_deg) == 3


def test_paper_method_on_the_paper_sensor_recovers_its_geometry() -> None:
    """Eq. 2-4 on noiseless outputs of the paper's sensor give back M, hence Table 1's angles."""
    m = paper_matrix()
    offset_v = np.array([0.012, -0.004, 0.021])
    b_ref_t = np.array([40e-6, 45e-6, 50e-6])
    v_cal = m * b_ref_t[None, :] + offset_v[:, None]
    result = paper_three_field(b_ref_t, v_cal, offset_v)
    geo = axis_geometry(np.linalg.inv(result.transfer_matrix_t_per_v))
    np.testing.assert_allclose(geo.sensitivity, PAPER_S_V_PER_T, rtol=1e-10)
    np.testing.assert_allclose(geo.inter_axis_angles_deg, [93.0110, 89.0075, 90.2592], atol=1e-3)


def test_after_calibration_the_virtual_axes_are_orthogonal_within_0_2_deg() -> None:
    """Table 1 'after': calibrate the paper's sensor, check the virtual axes on new data.

    Noise: the paper's 36-52 pT/sqrt(Hz) at 1 Hz times S ~ 2000 V/T is ~1e-7 V/sqrt(Hz), so a 1 s
    state mean has sigma ~ 1e-7 V; we take 1e-6 V per state mean (ten times worse).
    Tolerance: the virtual angles differ from 90 deg by the calibration's own error (its
    reported 1-sigma, ``before``) plus the check data's noise (``after``); independent, so each
    theta must be within 5 x hypot(both) of 90 deg. Both are ~1e-3 deg here, far inside the
    paper's 0.2 deg, which is asserted as well. Same for the virtual sensitivities around 1.
    """
    rng = np.random.default_rng(20190510)
    m = paper_matrix()
    offset_v = np.array([0.012, -0.004, 0.021])
    sigma_v = 1e-6
    field_t = 50e-6

    def outputs(b_t: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return m @ b_t + offset_v[:, None] + rng.normal(0.0, sigma_v, b_t.shape)

    b_plus = field_t * np.eye(3)
    cal = reversal(b_plus, outputs(b_plus), -b_plus, outputs(-b_plus), sigma_v=[sigma_v] * 3)
    b_check = rng.normal(0.0, field_t, (3, 24))
    after = virtual_axes(cal.transfer_matrix_t_per_v, cal.offset_v, b_check, outputs(b_check))
    before = axis_geometry(cal.sensitivity_matrix_v_per_t, cal.parameter_covariance)
    assert after.inter_axis_angles_sigma_deg is not None
    assert before.inter_axis_angles_sigma_deg is not None
    assert after.sensitivity_sigma is not None and before.sensitivity_sigma is not None

    np.testing.assert_allclose(before.max_non_orthogonality_deg, 3.011, atol=0.01)
    assert after.max_non_orthogonality_deg <= 0.2
    theta_tol = 5 * np.hypot(after.inter_axis_angles_sigma_deg, before.inter_axis_angles_sigma_deg)
    assert np.all(np.abs(after.inter_axis_angles_deg - 90.0) <= theta_tol)
    s_tol = 5 * np.hypot(after.sensitivity_sigma, before.sensitivity_sigma / before.sensitivity)
    assert np.all(np.abs(after.sensitivity - 1.0) <= s_tol)
    # Without calibration (A = diag(1/S), no cross terms) the virtual axes keep the 3 deg.
    naive = virtual_axes(np.diag(1 / np.diag(m)), offset_v, b_check, outputs(b_check))
    np.testing.assert_allclose(naive.max_non_orthogonality_deg, 3.011, atol=0.01)
