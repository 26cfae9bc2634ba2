"""node_common.resample is scipy's resample_poly without importing scipy.signal."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from node_common.resample import lowpass_taps, resample_poly

scipy_signal = pytest.importorskip("scipy.signal")

# to 16 kHz from 8, 11.025, 22.05, 32, 44.1, 48, 96 and 192 kHz, and a few odd ratios
RATIOS = [(2, 1), (320, 221), (320, 441), (1, 2), (160, 441), (1, 3), (1, 6), (1, 12),
          (20, 11), (16, 15), (40, 441)]


@pytest.mark.parametrize(("up", "down"), RATIOS)
def test_the_filter_is_firwins_kaiser_lowpass(up, down):
    m = max(up, down)
    expected = scipy_signal.firwin(2 * 10 * m + 1, 1.0 / m, window=("kaiser", 5.0)) * up
    np.testing.assert_allclose(lowpass_taps(up, down), expected, rtol=0, atol=1e-14)


@pytest.mark.parametrize(("up", "down"), RATIOS)
def test_the_output_is_resample_polys(up, down):
    rng = np.random.default_rng(up * 1000 + down)
    for n in (0, 1, 2, 7, 100, 1600, 4410):
        x = rng.normal(0.0, 8000.0, n)
        expected = scipy_signal.resample_poly(x, up, down)
        got = resample_poly(x, up, down)
        assert got.shape == expected.shape, (up, down, n)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)


def test_a_common_factor_is_reduced_and_one_to_one_is_a_copy():
    x = np.arange(10.0)
    np.testing.assert_array_equal(resample_poly(x, 3, 3), x)
    assert resample_poly(x, 3, 3) is not x
    np.testing.assert_allclose(resample_poly(x, 4, 2), resample_poly(x, 2, 1), atol=0)


def test_importing_it_loads_no_scipy():
    loaded = subprocess.run([sys.executable, "-c", "import sys, node_common.resample; "
                             "print(any(m.startswith('scipy') for m in sys.modules))"],
                            capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "False"
