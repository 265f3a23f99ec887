"""Coil-error separation: solve jointly for the sensor's M and the coil's own matrix C.

Model, per state k (K states taken with the sensor in several orientations on the stage):

    v_k = M R_k^T (C i_k + b + d t_k) + o + n_k

- ``R_k`` (3, 3): the sensor's orientation in the lab frame, ``R = Rz(angle) R_mount`` (right-hand
  about lab +z, then the mount: identity, 180 deg about lab x, or +90 deg about lab x); the sensor
  sees ``R^T B``. ``orientation_matrix`` builds it exactly as the virtual bench does.
- ``i_k`` (3,) A: the coil currents. ``C`` (3, 3) T/A: column ``j`` is ``constant_j`` times the
  unit vector of coil axis ``j`` in the lab frame, so the coil field is ``C i``.
- ``b`` (3,) T: the ambient field in the coil, lab frame; ``d`` (3,) T/s its drift, fitted only
  when the state times ``t_k`` are given.
- ``M`` (3, 3) V/T, ``o`` (3,) V: the sensor at orientation identity (rows ``S_i n_i``, as in the
  package docstring), so ``B = A (V - o)``, ``A = M^-1``, applies to the sensor upright at 0 deg.

Which frame: the lab frame is the stage's: z is the stage axis, x the axis of the re-mounts, and
the known rotations ``R_k`` tie the sensor's and the coil's axes to it. The coil's axes are
therefore *measured* in that frame, not assumed to be the frame.

Gauge freedoms (docs/decisions/coil-separation-gauge.md): ``(M G, G^-1 C, G^-1 b, G^-1 d)`` gives
the same outputs whenever ``G`` commutes with every relative rotation ``R_k R_0^T``. Rotations
about z alone leave ``G = a I + c e_z e_z^T + w [e_z]_x`` (a z scale and a z rotation); adding a
flip about x leaves ``G = diag(a, a, c)``, which still trades the coil's z constant against the
z column of M and so changes the sensor's angles. An orientation that tilts z into x or y (the
``"side-x"`` mount) leaves only ``G = a I``: the overall scale, coil constant against sensor
sensitivity, which no field-direction data can fix. It is fixed from the coil's certificate: the
mean of the three fitted constants is set to the mean of the nominal ones (and the sign so that
the fitted axes point along the nominal ones). ``separate_coil_errors`` checks the commutant
numerically and refuses a set that leaves more, saying which orientation to add. The ambient
field is separable from the offsets only if no direction is left unchanged by every relative
rotation (rotations about z alone leave b_z inside o); that is checked too.

Solution: Gauss-Newton on the whitened residuals (analytic Jacobian, scaled parameters, minimum
norm steps across the scale gauge), started from the nominal C with ``M``, ``o`` from a linear
fit of ``v_k`` against ``R_k^T C_nom i_k`` and then ``b``, ``o`` from a linear fit given that M.
The covariance is that of the gauge-fixed estimate, ``Z (Z^T J^T W J Z)^-1 Z^T`` with ``Z`` a
basis of the directions the scale constraint allows. Without ``sigma_v`` the noise of each output
is estimated from its residuals, with the ``3 K - (P - 1)`` degrees of freedom shared equally
between the three outputs (the parameters of C and b are common to all three; the split is an
approximation that is exact for equal noise), and the fit is repeated with those weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt
from scipy.linalg import null_space

from calibration._checks import (
    DEFAULT_MAX_CONDITION,
    DEFAULT_MIN_SPREAD,
    LAB_LABELS,
    as_array,
    require_finite,
    require_same_columns,
    require_spanning,
    require_well_conditioned,
)
from calibration.errors import (
    CalibrationError,
    GeometryError,
    IllConditionedError,
    ShapeError,
)
from calibration.geometry import AxisGeometry, axis_geometry
from calibration.results import FloatArray, JsonResult
from calibration.solvers import NoiseSource, _positive_sigma, _transfer_covariance

StageMount = Literal["upright", "flipped-x", "side-x"]
"""The mounts of ``instruments.interfaces.Mount``, spelled again here (calibration imports nothing
of instruments)."""

MOUNT_ROTATIONS: dict[str, FloatArray] = {
    "upright": np.eye(3),
    "flipped-x": np.diag([1.0, -1.0, -1.0]),
    "side-x": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}
"""R_mount per mount: identity, 180 deg about lab x, +90 deg about lab x."""

ORTHONORMAL_TOLERANCE = 1e-6
"""Largest accepted entry of |R^T R - I| and |det R - 1| for a given orientation."""

GAUGE_TOLERANCE = 1e-9
"""Relative singular value below which a gauge direction counts as free."""

MAX_ITERATIONS = 50
STEP_TOLERANCE = 1e-10
"""Gauss-Newton stops when the largest scaled step is below this (parameters are O(1) scaled;
the noise moves them by ~1e-6)."""

_SUGGESTIONS: tuple[tuple[str, float, StageMount], ...] = (
    ("the sensor side-x at 0 deg (turned +90 deg about lab x)", 0.0, "side-x"),
    ("the sensor flipped-x at 0 deg (turned 180 deg about lab x)", 0.0, "flipped-x"),
    ("the sensor upright at 90 deg", 90.0, "upright"),
    ("the sensor side-x at 90 deg", 90.0, "side-x"),
)


def orientation_matrix(angle_deg: float, mount: StageMount = "upright") -> FloatArray:
    """Return R (3, 3) = Rz(angle_deg) R_mount, the sensor's orientation in the lab frame."""
    if mount not in MOUNT_ROTATIONS:
        raise CalibrationError(
            f"mount = {mount!r} is not one of {', '.join(MOUNT_ROTATIONS)}; name the mount the "
            "sensor was in"
        )
    if not np.isfinite(angle_deg):
        raise CalibrationError(f"angle_deg = {angle_deg} must be a finite number of degrees")
    a = np.radians(angle_deg)
    c, s = np.cos(a), np.sin(a)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ MOUNT_ROTATIONS[mount]


def stage_rotations(
    angles_deg: npt.ArrayLike, mounts: str | tuple[str, ...] | list[str]
) -> FloatArray:
    """Return (K, 3, 3) orientations from K stage angles (deg) and one mount or K mounts."""
    angles = as_array(angles_deg, "angles_deg", (None,))
    names = [mounts] * angles.size if isinstance(mounts, str) else list(mounts)
    if len(names) != angles.size:
        raise ShapeError(
            f"angles_deg has {angles.size} entries but mounts has {len(names)}: give one mount "
            "per angle, or a single mount for all"
        )
    return np.stack([orientation_matrix(float(a), m) for a, m in zip(angles, names, strict=True)])  # type: ignore[arg-type]


# -- gauge analysis ------------------------------------------------------------------------------


def _relative(rotations: FloatArray) -> FloatArray:
    """Return the (K, 3, 3) relative rotations R_k R_0^T."""
    return np.einsum("kij,lj->kil", rotations, rotations[0])


def commutant_basis(rotations: npt.ArrayLike) -> FloatArray:
    """Return an orthonormal basis (m, 3, 3) of the matrices G commuting with every R_k R_0^T.

    ``m`` is the number of continuous gauge freedoms ``(M G, G^-1 C)`` of the coil-separation
    model (1, the overall scale, is the least possible: G = I always commutes).
    """
    rel = _relative(np.asarray(rotations, dtype=np.float64))
    rows = []
    eye = np.eye(3)
    for q in rel:
        # G q - q G = 0, as a linear map of vec(G): (I kron q^T - q kron I) in row-major vec.
        rows.append(np.kron(eye, q.T) - np.kron(q, eye))
    basis = null_space(np.vstack(rows), rcond=GAUGE_TOLERANCE)
    return basis.T.reshape(-1, 3, 3)


def ambient_blind_directions(rotations: npt.ArrayLike) -> FloatArray:
    """Return an orthonormal basis (m, 3) of lab directions b with R_k^T b the same for every k.

    Such an ambient component reads the same in every orientation, so it cannot be told from the
    offsets.
    """
    rot = np.asarray(rotations, dtype=np.float64)
    diffs = np.vstack([r.T - rot[0].T for r in rot[1:]]) if rot.shape[0] > 1 else np.zeros((3, 3))
    return null_space(diffs, rcond=GAUGE_TOLERANCE).T


def _describe(g: FloatArray) -> str:
    g = g / np.max(np.abs(g))
    g = np.where(np.abs(g) < 1e-9, 0.0, g)
    if np.allclose(g, np.diag(np.diag(g))):
        return "diag(" + ", ".join(f"{x:.3g}" for x in np.diag(g)) + ")"
    return "[" + "; ".join(", ".join(f"{x:.3g}" for x in row) for row in g) + "]"


def _gauge_problems(rot: FloatArray) -> tuple[int, int]:
    return commutant_basis(rot).shape[0], ambient_blind_directions(rot).shape[0]


def check_orientations(rotations: npt.ArrayLike) -> None:
    """Raise GeometryError if the (K, 3, 3) orientations leave a gauge beyond the overall scale.

    The message names the surviving freedom and an orientation that removes it.
    """
    rot = np.asarray(rotations, dtype=np.float64)
    basis = commutant_basis(rot)
    blind = ambient_blind_directions(rot)
    if basis.shape[0] <= 1 and blind.shape[0] == 0:
        return
    problems = []
    if basis.shape[0] > 1:
        eye = np.eye(3) / np.sqrt(3.0)
        extra = [g - np.sum(g * eye) * eye for g in basis]
        extra = [g for g in extra if np.max(np.abs(g)) > 1e-6]
        forms = ", ".join(_describe(g) for g in extra[: basis.shape[0] - 1])
        problems.append(
            f"{basis.shape[0] - 1} continuous gauge freedom(s) beyond the overall scale: "
            f"(M G, G^-1 C) fits the data equally for G = I + t X with X = {forms}, which "
            "changes the sensor's angles"
        )
    if blind.shape[0]:
        dirs = ", ".join("(" + ", ".join(f"{x:.3g}" for x in v) + ")" for v in blind)
        problems.append(
            f"the ambient field along {dirs} reads the same in every orientation and cannot be "
            "told from the offsets"
        )
    fix = ""
    for text, angle, mount in _SUGGESTIONS:
        trial = np.concatenate([rot, orientation_matrix(angle, mount)[None]])
        if _gauge_problems(trial) == (1, 0):
            fix = f"; add states with {text}"
            break
    n_orient = len(_group(rot)[1])
    raise GeometryError(
        f"the {n_orient} sensor orientation(s) do not separate the coil from the sensor: "
        f"{'; '.join(problems)}. The orientations must mix every lab axis with the others "
        "(rotations about one axis, even with a 180 deg flip about another, keep one axis "
        f"apart){fix}"
    )


def _group(rot: FloatArray) -> tuple[FloatArray, list[int]]:
    """Return the state -> orientation index (K,) and the first state of each orientation."""
    index = np.full(rot.shape[0], -1)
    firsts: list[int] = []
    for k in range(rot.shape[0]):
        for g, f in enumerate(firsts):
            if np.max(np.abs(rot[k] - rot[f])) < 1e-9:
                index[k] = g
                break
        else:
            index[k] = len(firsts)
            firsts.append(k)
    return index, firsts


# -- result --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CoilSeparationResult(JsonResult):
    """The sensor and the coil, solved together (model in the module docstring).

    Attributes:
        transfer_matrix_t_per_v: A = M^-1 (3, 3) T/V, for the sensor upright at 0 deg.
        offset_v: o (3,) V, free of the ambient field.
        sensitivity_matrix_v_per_t: M (3, 3) V/T, rows S_i n_i in the lab (stage) frame.
        sensor_axes: S_i, directions and inter-axis angles of M with 1-sigma (``axis_geometry``).
        coil_matrix_t_per_a: C (3, 3) T/A, column j = constant_j times unit axis j.
        coil_axes: the coil's constants (``sensitivity``, T/A), unit axes (rows), direction
            angles and inter-axis angles, with 1-sigma: the geometry of C^T.
        ambient_t: b (3,) T, lab frame (with the drift fitted: at the mean state time).
        ambient_drift_t_per_s: d (3,) T/s, or None (not fitted). Fields are in the certificate's
            scale (the gauge), which differs from the truth by the mean coil constant's error.
        parameter_names: names of the P fitted parameters, in the order of the covariance:
            M row-major, C row-major, b, o, then d when fitted.
        parameter_covariance: (P, P) covariance of the gauge-fixed parameters (SI units).
        sensor_covariance: (12, 12) covariance of [M | o] row-major (as TransferResult's).
        transfer_covariance: (12, 12) covariance of [A | o] row-major.
        residuals_v: (3, K) measured minus fitted outputs. residual_rms_v: (3,).
        noise_per_state_v: (3,) the 1-sigma per state used (given rms, or from the residuals).
        reduced_chi2: (3,) per output with ``sigma_v`` given, else None.
        noise_source: "given" or "residuals".
        n_states, n_orientations: K and the number of distinct orientations.
        orientation_of_state: (K,) index of each state's orientation, in order of first use.
        dof: 3 K - (P - 1), the spare degrees of freedom of the whole fit.
        iterations: Gauss-Newton iterations of the last pass.
        condition_number: cond(M).
        gauge: what was fixed and how, in words. gauge_scale_t_per_a: the mean coil constant.
        stage_angle_jacobian: (12, n_orientations) d[M | o]/d(angle error about lab z) per
            orientation, V/T and V per radian: how the estimate moves when one orientation was
            really turned by a small extra angle (for the uncertainty budget).
        drift_jacobian: (12, 3) d[M | o]/d(drift rate per lab component), per T/s, when state
            times were given but the drift not fitted; zeros when it was fitted (its effect is in
            the covariance); None without times.
    """

    SCHEMA: ClassVar[str] = "fluxcal.coil-separation/1"

    transfer_matrix_t_per_v: FloatArray
    offset_v: FloatArray
    sensitivity_matrix_v_per_t: FloatArray
    sensor_axes: AxisGeometry
    coil_matrix_t_per_a: FloatArray
    coil_axes: AxisGeometry
    ambient_t: FloatArray
    ambient_drift_t_per_s: FloatArray | None
    parameter_names: tuple[str, ...]
    parameter_covariance: FloatArray
    sensor_covariance: FloatArray
    transfer_covariance: FloatArray
    residuals_v: FloatArray
    residual_rms_v: FloatArray
    noise_per_state_v: FloatArray
    reduced_chi2: FloatArray | None
    noise_source: NoiseSource
    n_states: int
    n_orientations: int
    orientation_of_state: tuple[int, ...]
    dof: int
    iterations: int
    condition_number: float
    gauge: str
    gauge_scale_t_per_a: float
    stage_angle_jacobian: FloatArray
    drift_jacobian: FloatArray | None

    @property
    def coil_constant_t_per_a(self) -> FloatArray:
        """Return the (3,) fitted coil constants (column norms of C), T/A."""
        return self.coil_axes.sensitivity

    @property
    def coil_inter_axis_angles_deg(self) -> FloatArray:
        """Return the coil's (theta_xy, theta_yz, theta_zx) in degrees."""
        return self.coil_axes.inter_axis_angles_deg

    def calibrate(self, v_v: npt.ArrayLike) -> FloatArray:
        """Return B = A (V - o), (3, N) tesla in the sensor's frame, from (3, N) volts."""
        v = as_array(v_v, "v_v", (3, None))
        return self.transfer_matrix_t_per_v @ (v - self.offset_v[:, None])


# -- the solver ----------------------------------------------------------------------------------


@dataclass
class _Problem:
    rot: FloatArray  # (K, 3, 3)
    cur: FloatArray  # (3, K)
    v: FloatArray  # (3, K)
    t: FloatArray | None  # (K,) centred times, or None
    fit_drift: bool

    @property
    def n_params(self) -> int:
        return 27 if self.fit_drift else 24

    def unpack(self, p: FloatArray) -> tuple[FloatArray, ...]:
        m = p[0:9].reshape(3, 3)
        c = p[9:18].reshape(3, 3)
        b, o = p[18:21], p[21:24]
        d = p[24:27] if self.fit_drift else np.zeros(3)
        return m, c, b, o, d

    def field(self, p: FloatArray) -> FloatArray:
        _, c, b, _, d = self.unpack(p)
        f = c @ self.cur + b[:, None]
        if self.fit_drift:
            assert self.t is not None
            f = f + d[:, None] * self.t[None, :]
        return f

    def model(self, p: FloatArray) -> FloatArray:
        m, _, _, o, _ = self.unpack(p)
        g = np.einsum("kji,jk->ik", self.rot, self.field(p))  # R_k^T f_k
        return m @ g + o[:, None]

    def jacobian(self, p: FloatArray) -> FloatArray:
        """Return d model / d p as (3, K, P)."""
        m, *_ = self.unpack(p)
        k = self.cur.shape[1]
        g = np.einsum("kji,jk->ik", self.rot, self.field(p))
        h = np.einsum("ij,klj->kil", m, self.rot)  # H_k = M R_k^T
        jac = np.zeros((3, k, self.n_params))
        for i in range(3):
            jac[i, :, 3 * i : 3 * i + 3] = g.T
            jac[i, :, 21 + i] = 1.0
        jac[:, :, 9:18] = np.einsum("kic,dk->ikcd", h, self.cur).reshape(3, k, 9)
        jac[:, :, 18:21] = h.transpose(1, 0, 2)
        if self.fit_drift:
            assert self.t is not None
            jac[:, :, 24:27] = h.transpose(1, 0, 2) * self.t[None, :, None]
        return jac

    def data_derivative_angle(self, p: FloatArray, members: FloatArray) -> FloatArray:
        """Return (3, K) d v / d(extra rotation about lab z) of the states in ``members``."""
        m, *_ = self.unpack(p)
        jz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        # R -> Rz(e) R: the sensor sees R^T Rz(e)^T f = R^T (I - e Jz) f.
        jf = jz @ self.field(p)
        out = m @ np.einsum("kji,jk->ik", self.rot, -jf)
        return out * members[None, :]


def _names(fit_drift: bool) -> tuple[str, ...]:
    names = [f"M{i + 1}{'xyz'[j]}" for i in range(3) for j in range(3)]
    names += [f"C{'xyz'[i]}{j + 1}" for i in range(3) for j in range(3)]
    names += [f"b_{a}" for a in "xyz"] + [f"o{i + 1}" for i in range(3)]
    if fit_drift:
        names += [f"d_{a}" for a in "xyz"]
    return tuple(names)


def _check_rotations(rot: FloatArray) -> None:
    for k, r in enumerate(rot):
        err = max(float(np.max(np.abs(r.T @ r - np.eye(3)))), abs(float(np.linalg.det(r)) - 1))
        if err > ORTHONORMAL_TOLERANCE:
            raise CalibrationError(
                f"rotations[{k}] is not a proper rotation (|R^T R - I| or |det R - 1| is "
                f"{err:.3g} > {ORTHONORMAL_TOLERANCE:g}): pass the sensor's orientation matrices "
                "Rz(angle) R_mount (see orientation_matrix), not transposed or scaled ones"
            )


def _fix_gauge(p: FloatArray, nominal: FloatArray, fit_drift: bool) -> FloatArray:
    """Rescale (M a, C / a, b / a, d / a) so that mean |C_j| = mean |C_nom,j|, axes along C_nom."""
    c = p[9:18].reshape(3, 3)
    a = float(np.mean(np.linalg.norm(c, axis=0)) / np.mean(np.linalg.norm(nominal, axis=0)))
    if np.sum(c * nominal) < 0:
        a = -a
    q = p.copy()
    q[0:9] *= a
    q[9:21] /= a
    if fit_drift:
        q[24:27] /= a
    return q


def _constraint_gradient(p: FloatArray) -> FloatArray:
    c = p[9:18].reshape(3, 3)
    grad = np.zeros(p.size)
    grad[9:18] = (c / np.linalg.norm(c, axis=0)[None, :] / 3.0).ravel()
    return grad


def _gauss_newton(
    prob: _Problem, p0: FloatArray, sigma: FloatArray, scale: FloatArray, nominal: FloatArray
) -> tuple[FloatArray, int]:
    p = _fix_gauge(p0, nominal, prob.fit_drift)

    def cost(q: FloatArray) -> float:
        return float(np.sum(((prob.model(q) - prob.v) / sigma) ** 2))

    current = cost(p)
    for it in range(1, MAX_ITERATIONS + 1):
        r = ((prob.model(p) - prob.v) / sigma).ravel()
        jw = (prob.jacobian(p) / sigma[:, :, None]).reshape(r.size, -1) * scale[None, :]
        step = np.linalg.lstsq(jw, -r, rcond=1e-12)[0]
        t = 1.0
        while True:
            trial = _fix_gauge(p + t * step * scale, nominal, prob.fit_drift)
            new = cost(trial)
            if new <= current * (1 + 1e-12) or t < 1e-3:
                break
            t /= 2
        p, current = trial, new
        if float(np.max(np.abs(t * step))) < STEP_TOLERANCE * max(
            1.0, float(np.max(np.abs(p / scale)))
        ):
            return p, it
    raise IllConditionedError(
        f"coil separation did not converge in {MAX_ITERATIONS} Gauss-Newton iterations (last "
        f"scaled step {float(np.max(np.abs(step))):.3g}): the states may mix up orientations and "
        "currents; check that each state's rotation matches the sensor's real mount and angle"
    )


def separate_coil_errors(
    rotations: npt.ArrayLike,
    currents_a: npt.ArrayLike,
    v_v: npt.ArrayLike,
    *,
    nominal_coil_t_per_a: npt.ArrayLike,
    sigma_v: npt.ArrayLike | None = None,
    times_s: npt.ArrayLike | None = None,
    fit_drift: bool = True,
    max_condition: float = DEFAULT_MAX_CONDITION,
    min_spread: float = DEFAULT_MIN_SPREAD,
) -> CoilSeparationResult:
    """Solve v_k = M R_k^T (C i_k + b) + o for M, C, b, o together (module docstring).

    Args:
        rotations: (K, 3, 3) the sensor's orientation per state (``orientation_matrix``).
        currents_a: (3, K) coil currents per state, amperes.
        v_v: (3, K) the outputs per state (state means), volts.
        nominal_coil_t_per_a: (3, 3) the certificate's C (column j = constant_j times the nominal
            axis j); the start of the fit, and its mean constant fixes the overall scale.
        sigma_v: (3,) or (3, K) 1-sigma of each state mean, volts; else from the residuals.
        times_s: (K,) state times, seconds; with ``fit_drift`` a linear ambient drift is fitted.
        fit_drift: fit the drift when times are given (else only report its Jacobian).

    Raises:
        ShapeError, NonFiniteError: bad arrays. CalibrationError: a rotation that is not one.
        GeometryError: orientations that leave a gauge beyond the scale (says which to add), or
            coil fields that do not span 3-D.
        IllConditionedError: a singular M or C, or parameters the data do not determine.
    """
    rot = np.array(rotations, dtype=np.float64)
    if rot.ndim != 3 or rot.shape[1:] != (3, 3):
        raise ShapeError(f"rotations must have shape (K, 3, 3), got {rot.shape}")
    cur = as_array(currents_a, "currents_a", (3, None))
    v = as_array(v_v, "v_v", (3, None))
    nominal = as_array(nominal_coil_t_per_a, "nominal_coil_t_per_a", (3, 3))
    require_same_columns(cur, "currents_a", v, "v_v")
    if rot.shape[0] != v.shape[1]:
        raise ShapeError(
            f"rotations holds {rot.shape[0]} orientation(s) but v_v has {v.shape[1]} state(s): "
            "give one rotation per state"
        )
    require_finite(rot.reshape(rot.shape[0], 9).T, "rotations", [f"entry {e}" for e in range(9)])
    require_finite(cur, "currents_a", ("coil x", "coil y", "coil z"))
    require_finite(v, "v_v")
    require_finite(nominal, "nominal_coil_t_per_a", LAB_LABELS)
    require_well_conditioned(
        nominal,
        "nominal_coil_t_per_a",
        max_condition,
        column_labels=("coil axis 1", "coil axis 2", "coil axis 3"),
        row_labels=LAB_LABELS,
        unit="T/A",
    )
    _check_rotations(rot)
    k = v.shape[1]
    t = None
    if times_s is not None:
        t_raw = as_array(times_s, "times_s", (k,))
        require_finite(t_raw, "times_s")
        t = t_raw - t_raw.mean()
    prob = _Problem(rot, cur, v, t, fit_drift=t is not None and fit_drift)
    n_par = prob.n_params
    if 3 * k - (n_par - 1) < 3:
        raise GeometryError(
            f"{k} states give {3 * k} equations for {n_par - 1} free parameters: take at least "
            f"{(n_par + 2) // 3 + 1} states (e.g. 0 and +/-x, +/-y, +/-z in each orientation)"
        )
    check_orientations(rot)
    index, _ = _group(rot)
    n_orient = int(index.max()) + 1

    # Start: nominal C, M and o from the linear fit against R_k^T C_nom i_k, then b and o.
    x = np.einsum("kji,jk->ik", rot, nominal @ cur)
    require_spanning(x, "R_k^T C_nom i_k (the coil fields seen by the sensor)", min_spread, True, 4)
    design = np.column_stack([x.T, np.ones(k)])
    sol = np.linalg.lstsq(design, v.T, rcond=None)[0]
    m0 = sol[:3].T
    require_well_conditioned(m0, "the starting M (linear fit with the nominal coil)", max_condition)
    h0 = np.einsum("ij,klj->kil", m0, rot)  # (K, 3, 3)
    lin = np.concatenate([h0, np.broadcast_to(np.eye(3), (k, 3, 3))], axis=2).reshape(3 * k, 6)
    rhs = (v - m0 @ x).T.reshape(3 * k)
    bo = np.linalg.lstsq(lin, rhs, rcond=None)[0]
    p0 = np.concatenate([m0.ravel(), nominal.ravel(), bo[:3], bo[3:], np.zeros(n_par - 24)])

    field_scale = float(np.sqrt(np.mean(np.sum((nominal @ cur) ** 2, axis=0)))) or 1.0
    volt_scale = float(np.sqrt(np.mean(np.sum((v - v.mean(axis=1, keepdims=True)) ** 2, axis=0))))
    volt_scale = volt_scale or 1.0
    c_scale = float(np.mean(np.linalg.norm(nominal, axis=0)))
    scale = np.concatenate(
        [
            np.full(9, volt_scale / field_scale),
            np.full(9, c_scale),
            np.full(3, field_scale),
            np.full(3, volt_scale),
            np.full(
                n_par - 24, field_scale / max(float(np.ptp(t)) if t is not None else 1.0, 1e-9)
            ),
        ]
    )

    if sigma_v is not None:
        sigma = _positive_sigma(sigma_v, k)
        p, iterations = _gauss_newton(prob, p0, sigma, scale, nominal)
        source: NoiseSource = "given"
    else:
        p, _ = _gauss_newton(prob, p0, np.ones((3, k)), scale, nominal)
        res = v - prob.model(p)
        per_output_dof = (3 * k - (n_par - 1)) / 3.0
        noise = np.sqrt(np.sum(res**2, axis=1) / per_output_dof)
        if np.any(noise <= 0):
            noise = np.where(noise > 0, noise, np.max(noise) or 1.0)
        sigma = np.broadcast_to(noise[:, None], (3, k)).copy()
        p, iterations = _gauss_newton(prob, p, sigma, scale, nominal)
        source = "residuals"

    # Covariance of the gauge-fixed estimate, in scaled parameters.
    jw = (prob.jacobian(p) / sigma[:, :, None]).reshape(3 * k, -1) * scale[None, :]
    z = null_space((_constraint_gradient(p) * scale)[None, :])
    info = z.T @ jw.T @ jw @ z
    eigval, eigvec = np.linalg.eigh(info)
    if eigval[0] <= eigval[-1] * 1e-14:
        weak = z @ eigvec[:, 0]
        names = _names(prob.fit_drift)
        top = np.argsort(-np.abs(weak))[:4]
        combo = " ".join(f"{weak[j]:+.2f} {names[j]}" for j in top)
        raise IllConditionedError(
            f"the data do not determine the combination {combo} of the scaled parameters "
            f"(information eigenvalue ratio {eigval[0] / eigval[-1]:.3g}): apply currents along "
            "all three coil axes in every orientation, and several orientations"
        )
    cov_scaled = z @ np.linalg.solve(info, z.T)
    cov = cov_scaled * np.outer(scale, scale)

    m, c, b, o, d = prob.unpack(p)
    cond = require_well_conditioned(m, "the fitted M", max_condition, offset_v=o)
    a = np.linalg.inv(m)
    keep = [0, 1, 2, 21, 3, 4, 5, 22, 6, 7, 8, 23]  # [M | o] row-major
    sensor_cov = cov[np.ix_(keep, keep)]
    c_t_cov_index = [9 + 3 * r + j for j in range(3) for r in range(3)]  # C^T row-major
    coil_cov = cov[np.ix_(c_t_cov_index, c_t_cov_index)]

    residuals = v - prob.model(p)
    dof = 3 * k - (n_par - 1)
    chi2 = None
    if source == "given":
        chi2 = np.sum((residuals / sigma) ** 2, axis=1) / (dof / 3.0)

    def response(delta_v: FloatArray) -> FloatArray:
        """[M | o] change of the estimate when the data change by delta_v (3, K)."""
        dp = scale * (cov_scaled @ (jw.T @ (delta_v / sigma).ravel()))
        return dp[keep]

    stage_jac = np.column_stack(
        [
            response(prob.data_derivative_angle(p, (index == g).astype(float)))
            for g in range(n_orient)
        ]
    )
    drift_jac = None
    if t is not None:
        if prob.fit_drift:
            drift_jac = np.zeros((12, 3))
        else:
            h = np.einsum("ij,klj->kil", m, rot)
            drift_jac = np.column_stack([response(h[:, :, ax].T * t[None, :]) for ax in range(3)])

    scale_t_per_a = float(np.mean(np.linalg.norm(nominal, axis=0)))
    gauge = (
        "overall scale (coil constant against sensor sensitivity): the mean of the three fitted "
        f"coil constants is fixed to the certificate's mean, {scale_t_per_a:.6g} T/A, and the "
        "fitted coil axes point along the nominal ones; everything else (the coil's axis "
        "directions, relative constants and non-orthogonality) is measured"
    )
    return CoilSeparationResult(
        transfer_matrix_t_per_v=a,
        offset_v=o,
        sensitivity_matrix_v_per_t=m,
        sensor_axes=axis_geometry(m, sensor_cov),
        coil_matrix_t_per_a=c,
        coil_axes=axis_geometry(c.T, coil_cov, sensitivity_unit="T/A"),
        ambient_t=b,
        ambient_drift_t_per_s=d if prob.fit_drift else None,
        parameter_names=_names(prob.fit_drift),
        parameter_covariance=cov,
        sensor_covariance=sensor_cov,
        transfer_covariance=_transfer_covariance(a, sensor_cov),  # type: ignore[arg-type]
        residuals_v=residuals,
        residual_rms_v=np.sqrt(np.mean(residuals**2, axis=1)),
        noise_per_state_v=np.sqrt(np.mean(sigma**2, axis=1)),
        reduced_chi2=chi2,
        noise_source=source,
        n_states=k,
        n_orientations=n_orient,
        orientation_of_state=tuple(int(g) for g in index),
        dof=dof,
        iterations=iterations,
        condition_number=cond,
        gauge=gauge,
        gauge_scale_t_per_a=scale_t_per_a,
        stage_angle_jacobian=stage_jac,
        drift_jacobian=drift_jac,
    )


__all__ = [
    "MOUNT_ROTATIONS",
    "CoilSeparationResult",
    "StageMount",
    "ambient_blind_directions",
    "check_orientations",
    "commutant_basis",
    "orientation_matrix",
    "separate_coil_errors",
    "stage_rotations",
]
