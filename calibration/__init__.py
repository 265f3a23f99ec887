"""fluxcal's calibration core: pure numpy/scipy, no I/O, no Qt.

The model
---------
All vectors are columns in the *lab frame*: the right-handed x, y, z frame of the tri-axis
Helmholtz coil's nominal axes, in which the reference fields are stated. A tri-axis sensor's three
raw outputs, in volts, are

    V = M B + o + n                                                    (paper eq. 5-6)

- ``B`` (3,) tesla: the field at the sensor, lab frame.
- ``M`` (3, 3) V/T: row ``i`` is ``S_i n_i``, the effective sensitivity of sensing axis ``i``
  times its unit sensing direction ``n_i = (cos alpha_i, cos beta_i, cos gamma_i)``. Rows index
  the sensor's outputs (1, 2, 3); columns index the lab axes (x, y, z).
- ``o`` (3,) volts: the offsets; ``n`` the noise.

The calibrated field is

    B = A (V - o),   A = M^-1   (T/V)                                   (paper eq. 1)

so row ``j`` of ``A`` gives lab component ``j`` (x, y, z) and column ``i`` weighs output ``i``.
The paper's three-field method is ``A = B_ref V_cal^-1`` (eq. 2-4), with column ``j`` of
``V_cal`` the outputs under the reference field along lab axis ``j``.

A record of N samples is an array of shape (3, N): one column per sample. Angles are reported in
degrees at the edges (results), radians inside. Every quantity is SI (tesla, volt, second, hertz);
conversion to uT, nT or pT happens only where a person reads it.
"""
