"""Live streams: raw and calibrated buffers in step, recalibration, a restarted DAQ clock."""

from __future__ import annotations

import numpy as np
import pytest

from app.gui.streams import LiveStreams
from instruments.sim.scenario import SensorSpec


def _calibration() -> dict[str, object]:
    m = SensorSpec().matrix_v_per_t()
    return {
        "schema": "fluxcal.calibration/1",
        "transfer_matrix_t_per_v": np.linalg.inv(m).tolist(),
        "offset_v": [0.0, 0.0, 0.0],
    }


def test_streams_keep_field_in_step_and_recompute_on_a_new_calibration() -> None:
    s = LiveStreams(rate_hz=1000.0, history_s=1.0)
    m = SensorSpec().matrix_v_per_t()
    b = np.array([25e-6, 0.0, -39e-6])
    v = np.repeat((m @ b)[:, None], 100, axis=1)
    s.append(np.arange(100) / 1000.0, v)
    assert np.all(np.isnan(s.field.values()))  # no calibration yet: no field
    s.set_calibration(_calibration())
    field = s.field.values()
    assert field.shape == (4, 100)
    np.testing.assert_allclose(field[:3, -1], b, atol=1e-15)
    assert field[3, -1] == pytest.approx(float(np.linalg.norm(b)), rel=1e-12)
    reading = s.latest(0.05)
    assert reading is not None and reading.heading_deg == pytest.approx(0.0, abs=1e-9)


def test_a_restarted_daq_clock_continues_the_time_axis() -> None:
    s = LiveStreams(rate_hz=1000.0, history_s=1.0)
    s.append(np.arange(50) / 1000.0 + 5.0, np.zeros((3, 50)))
    s.append(np.arange(50) / 1000.0, np.ones((3, 50)))  # a new acquisition starts at t = 0
    t = s.raw.times()
    assert np.all(np.diff(t) > 0)
    assert s.received == 100
    assert t[50] == pytest.approx(t[49] + 0.001)


def test_a_recalibration_recomputes_every_kept_sample_chunk_by_chunk_in_order() -> None:
    from app.gui.streams import RECOMPUTE_CHUNK

    n = 2 * RECOMPUTE_CHUNK + 123  # two whole chunks and a part, in a buffer that wrapped
    s = LiveStreams(rate_hz=1000.0, history_s=n / 1000.0)
    rng = np.random.default_rng(8)
    v = rng.normal(scale=0.1, size=(3, n + 500))
    s.append(np.arange(n + 500) / 1000.0, v)
    s.set_calibration(_calibration())
    a = np.asarray(_calibration()["transfer_matrix_t_per_v"])
    expected = a @ v[:, -n:]
    np.testing.assert_array_equal(s.field.times(), s.raw.times())
    np.testing.assert_allclose(s.field.values()[:3], expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(
        s.field.values()[3], np.linalg.norm(expected, axis=0), rtol=1e-12, atol=1e-18
    )
