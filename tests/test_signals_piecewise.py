"""``rtloop.signals.Piecewise``: one waveform after another; ``value`` and ``sample`` agree, each segment
plays from its own time 0, and a crossfade leaves no jump."""

from __future__ import annotations

import numpy as np
import pytest

from rtloop import signals


def _wave() -> signals.Piecewise:
    return signals.Piecewise(
        [
            (0.0, signals.Steps([0.0], [0.0], 0.0), 0.0),
            (0.1, signals.Steps([0.0, 0.05], [20.0, 60.0], 0.0), 0.0),
            (0.2, signals.Sine(10.0, 25.0, 50.0), 0.02),
        ]
    )


def test_value_and_sample_agree() -> None:
    w = _wave()
    t = np.linspace(-0.01, 0.3, 3001)
    np.testing.assert_allclose(w.sample(t), [w.value(float(x)) for x in t], rtol=0, atol=1e-12)


def test_segments_play_from_their_own_start() -> None:
    w = _wave()
    assert w.value(0.05) == 0.0
    assert w.value(0.1) == 20.0 and w.value(0.1499) == 20.0 and w.value(0.15) == 60.0  # step on its instant
    assert w.value(0.25) == pytest.approx(signals.Sine(10.0, 25.0, 50.0).value(0.05), abs=1e-6)


def test_crossfade_has_no_jump() -> None:
    w = _wave()
    t = np.arange(0.19, 0.23, 1e-5)
    x = w.sample(t)
    assert np.max(np.abs(np.diff(x))) < 0.1  # V per 10 µs: the sine's own slope is ≈ 0.016
    assert x[0] == 60.0


def test_empty_is_refused() -> None:
    with pytest.raises(ValueError):
        signals.Piecewise([])
