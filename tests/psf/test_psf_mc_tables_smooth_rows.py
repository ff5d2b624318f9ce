"""The fit table's smoother done for all ln rho rows at once (analysis/psf_mc_tables.py, _smooth_rows, used by
smooth_table and load_table) gives the row-by-row smoother's numbers (_smooth_row, the implementation the
smoothed tables were validated with, docs/physics.md section 15) to rounding, on every shipped fit table and both
detections; a model loads and smooths only the detection it reads."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis import psf_mc_tables as T
from labrig.analysis.psf_mc import MCTransportModel
from labrig.errors import InputError


def row_by_row(tab: T.MCTable, det: str, h: float = T.SMOOTH_BANDWIDTH, degree: int = T.SMOOTH_DEGREE):
    dl = T._bin_width(tab)
    rows = [T._smooth_row(tab.lnD[det][i], tab.lnV[det][i], tab.tail[det][i], dl, h, degree)[:2]
            for i in range(tab.u.size)]
    return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])


@pytest.mark.parametrize("g,n", T.available_tables("fit"))
def test_all_rows_at_once_equal_row_by_row_on_the_shipped_tables(g, n):
    raw = T.load_table(g, n, "fit", 0.0)
    st = T.smooth_table(raw)
    assert set(st.lnD) == set(raw.lnD) == set(T.DETECTIONS)
    for det in T.DETECTIONS:
        D, V = row_by_row(raw, det)
        changed = D != raw.lnD[det]
        assert changed.mean() > 0.3  # the comparison is over smoothed bins, not only the kept ones
        # ln D spans hundreds of e-folds: the difference is a few ulps of the values
        np.testing.assert_allclose(st.lnD[det], D, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(st.lnV[det], V, rtol=1e-13, atol=1e-11)
        # what was kept raw is kept bit for bit
        np.testing.assert_array_equal(st.lnD[det][~changed], raw.lnD[det][~changed])


def test_other_bandwidths_and_degrees_and_chunking_agree():
    raw = T.load_table(0.8, 1.4, "fit", 0.0)
    dl = T._bin_width(raw)
    for h, degree, chunk in ((0.1, 1, 81), (0.5, 2, 3)):
        D, V = row_by_row(raw, "flux", h, degree)
        D2, V2 = T._smooth_rows(raw.lnD["flux"], raw.lnV["flux"], raw.tail["flux"], dl, h, degree, chunk)
        np.testing.assert_allclose(D2, D, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(V2, V, rtol=1e-13, atol=1e-11)


def test_a_model_smooths_only_its_detection_and_reads_the_same_numbers():
    whole = T.smooth_table(T.load_table(0.6, 1.41, "fit", 0.0))
    T._TABLES.clear()
    cam = T.load_table(0.6, 1.41, "fit", None, "camera")
    assert set(cam.lnD) == set(cam.lnV) == set(cam.core) == set(cam.tail) == {"camera"}
    np.testing.assert_array_equal(cam.lnD["camera"], whole.lnD["camera"])
    np.testing.assert_array_equal(cam.lnV["camera"], whole.lnV["camera"])
    assert cam.meta["smooth_bandwidth"] == T.SMOOTH_BANDWIDTH
    m = MCTransportModel(g=0.6, n=1.41, detection="flux")
    assert set(m.table.lnD) == {"flux"}
    np.testing.assert_array_equal(m.table.lnD["flux"], whole.lnD["flux"])
    # with every detection smoothed already, one is taken from it (not smoothed again) and equal
    full = T.load_table(0.6, 1.41, "fit")
    T._TABLES.pop((0.6, 1.41, "fit", T.SMOOTH_BANDWIDTH, "flux"))
    again = T.load_table(0.6, 1.41, "fit", None, "flux")
    assert again.lnD["flux"] is full.lnD["flux"]
    # the raw and the world's tables hold both detections whatever is asked
    assert set(T.load_table(0.6, 1.41, "world", None, "camera").lnD) == set(T.DETECTIONS)


def test_bad_detection_is_named():
    with pytest.raises(InputError, match="detection"):
        T.load_table(0.6, 1.41, "fit", None, "photodiode")
    with pytest.raises(InputError, match="detection"):
        T.smooth_table(T.load_table(0.6, 1.41, "fit", 0.0), detections=("photodiode",))
