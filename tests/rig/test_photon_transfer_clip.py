"""labrig.photon_transfer's outlier clip on a field that is mostly dark: the pair difference's variance grows with
the level, so a 6-sigma clip against the whole frame's spread cuts the bright bins' noise (a frame 90 % at 5 % of
the range: their variance read 13 % low, K 5.82 against 5.0). Truth: a simulated Poisson-Gaussian sensor."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from labrig.photon_transfer import _pair_stat

K, READ_E, BLACK, WHITE = 5.0, 2.5, 64.0, 4095.0


def _capture(level_counts: np.ndarray, rng: np.random.Generator) -> SimpleNamespace:
    """Two frames of a 12-bit sensor (K e-/count, READ_E e- read noise) at the mean levels above black given."""
    frames = []
    for _ in range(2):
        e = rng.poisson(level_counts * K) + READ_E * rng.standard_normal(level_counts.shape)
        frames.append(np.clip(np.round(e / K + BLACK), 0, WHITE))
    pf = {"black_level": [BLACK] * 2, "white_level": [WHITE] * 2, "exposure_s": [0.01] * 2, "gain": [1.0] * 2}
    return SimpleNamespace(per_frame=pf, frames=np.array(frames, dtype=np.uint16), name="c", n_frames=2)


@pytest.mark.parametrize("field", ["ramp", "mostly dark"])
def test_each_level_bin_keeps_its_own_noise(field):
    h, w = 480, 640
    if field == "ramp":
        lev = np.repeat(np.linspace(50.0, 2700.0, w)[None, :], h, 0)
    else:  # 10 % of the frame bright, the rest at 5 % of it (a sample on a dark background)
        lev = np.full((h, w), 135.0)
        lev[:, : w // 10] = 2700.0
        lev = lev * np.linspace(0.9, 1.0, w)[None, :]
    cap = _capture(lev, np.random.default_rng(1))
    st = _pair_stat(cap, 0, cap, 1, False, None)
    assert st is not None
    truth = st.mean / K + (READ_E / K) ** 2 + 1.0 / 12.0  # EMVA 1288 sec. 2.2, counts^2
    # each bin's variance within its sampling error (2 var^2 / n: about 6 % for 400 pixels; 4 sds)
    assert np.all(np.abs(st.var / truth - 1.0) < 4.0 * np.sqrt(2.0 / st.n) + 0.01), st.var / truth
    slope = np.polyfit(st.mean, st.var, 1, w=st.n / truth)[0]
    assert 1.0 / slope == pytest.approx(K, rel=0.02)
