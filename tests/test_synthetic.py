"""Synthetic recordings: the excitation is continuous, so a reading lags the drive by one fine step only."""

from __future__ import annotations

import numpy as np

from rtloop.signals import Sine
from sim_backends.config import PlantConfig
from sim_backends.synthetic import oversampling, synthesize


def test_oversampling_divides_the_period_into_internal_steps() -> None:
    assert oversampling(5000.0, 2e-5) == 10
    assert oversampling(3000.0, 2e-5) == 17  # 333 µs in steps of at most 20 µs
    assert oversampling(1e6, 2e-5) == 1


def test_reading_lags_the_drive_by_one_fine_step_not_one_sample() -> None:
    cfg = PlantConfig.model_validate(
        {"hysteresis": {"kind": "bouc_wen", "alpha": 0.0}}
    )  # z = d·u, ideal rest
    f, rate = 100.0, 5000.0
    rec = synthesize(cfg, Sine(50.0, f, 50.0), rate, 0.2)
    d = cfg.hysteresis.d_um_per_v
    m = oversampling(rate, cfg.internal_step_s)
    expected = d * Sine(50.0, f, 50.0).sample(rec["t_s"] - 1.0 / (rate * m))
    np.testing.assert_allclose(rec["x_um"][1:], expected[1:], atol=1e-9)  # [0]: the plant at rest
    assert np.all(np.isnan(rec["f_n"]))  # no load sensor on the ideal plant
