"""WSD schedule: closed-form values at phase boundaries and inside phases, rescaling, errors."""

from __future__ import annotations

from fractions import Fraction

import pytest

from geoworld_cli.errors import ConfigError
from geoworld_cli.training.schedule import WSDSchedule

PAPER_SFT = WSDSchedule(7.5e-5, 4.25e-4, 0.0, 4500, 85500, 4500)


def reference_lr(step, start, peak, final, w, c, d):
    """Independent piecewise-linear reference in exact rational arithmetic."""
    start, peak, final = Fraction(start), Fraction(peak), Fraction(final)
    if step < w:
        return start + (peak - start) * Fraction(step, w)
    if step < w + c:
        return peak
    if step >= w + c + d:
        return final
    return peak + (final - peak) * Fraction(step - w - c, d)


def test_paper_boundaries_closed_form():
    s = PAPER_SFT
    assert s.total_steps == 94_500
    assert s.lr_at(0) == 7.5e-5  # the first update uses start_lr
    assert s.lr_at(2250) == pytest.approx((7.5e-5 + 4.25e-4) / 2, rel=1e-12)  # warmup middle
    assert s.lr_at(4500) == 4.25e-4  # peak reached at the end of the warmup
    assert s.lr_at(4500 + 85_499) == 4.25e-4  # last constant step
    assert s.lr_at(90_000) == 4.25e-4  # decay starts from the peak
    assert s.lr_at(90_000 + 1125) == pytest.approx(0.75 * 4.25e-4, rel=1e-12)
    assert s.lr_at(94_500) == 0.0
    assert s.lr_at(10**7) == 0.0  # stays at final_lr


@pytest.mark.parametrize(
    "params",
    [
        (7.5e-5, 4.25e-4, 0.0, 4500, 85500, 4500),
        (5e-5, 2e-4, 0.0, 2000, 18000, 5000),
        (1e-3, 1e-3, 1e-5, 0, 10, 7),  # no warmup
        (0.0, 1.0, 0.5, 3, 0, 0),  # warmup only
        (2.0, 1.0, 3.0, 5, 2, 3),  # "warmup" downwards, "decay" upwards: still linear
    ],
)
def test_matches_exact_reference_everywhere(params):
    s = WSDSchedule(*params)
    for step in range(0, s.total_steps + 3, max(1, s.total_steps // 997)):
        expected = float(reference_lr(step, *params))
        assert s.lr_at(step) == pytest.approx(expected, rel=1e-12, abs=1e-18), step


def test_monotone_shape():
    s = WSDSchedule(1e-4, 1e-3, 1e-5, 10, 20, 10)
    lrs = [s.lr_at(i) for i in range(s.total_steps + 1)]
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:11], strict=True))
    assert set(lrs[10:30]) == {1e-3}
    assert all(a > b for a, b in zip(lrs[30:40], lrs[31:41], strict=True))
    assert lrs[-1] == 1e-5


def test_scaled_to_keeps_phase_shares():
    s = PAPER_SFT.scaled_to(100)
    assert (s.warmup_steps, s.constant_steps, s.decay_steps) == (5, 90, 5)
    assert s.lr_at(5) == 4.25e-4 and s.lr_at(100) == 0.0
    assert PAPER_SFT.scaled_to(PAPER_SFT.total_steps) is PAPER_SFT
    tiny = WSDSchedule(0.0, 1.0, 0.0, 1, 0, 1).scaled_to(1)
    assert tiny.total_steps == 1
    assert tiny.warmup_steps + tiny.constant_steps + tiny.decay_steps == 1


def test_invalid_values_are_config_errors():
    with pytest.raises(ConfigError, match="lr"):
        WSDSchedule(0.0, -1.0, 0.0, 1, 1, 1)
    with pytest.raises(ConfigError, match="warmup_steps"):
        WSDSchedule(0.0, 1.0, 0.0, -1, 1, 1)
    with pytest.raises(ConfigError, match="> 0"):
        WSDSchedule(0.0, 1.0, 0.0, 0, 0, 0)
    with pytest.raises(ConfigError, match="max_steps"):
        PAPER_SFT.scaled_to(0)
    with pytest.raises(ValueError):
        PAPER_SFT.lr_at(-1)
