"""fit_session's texture mode (labrig/psf_archive.py; docs/physics.md section 15): on the simulated rig (a small
world, the green line), skin's melanin texture is estimated and its covariance taken by the fit ("auto"); a
phantom fits with independent bins and keeps the fingerprint it had before the option; "on" fits it with the full
covariance; a wrong mode is refused naming the input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from _labrig_testing.benches import load_bench

from labrig.errors import InputError
from labrig.psf_archive import fit_path, fit_session
from labrig.session import open_session
from labrig.ui.demo import SAMPLE_OPTICS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    bench = load_bench("psf_coverage")
    return bench.capture_session(tmp_path_factory.mktemp("tex"), 1000, ["phantom_0.5", "skin"], ["green"])


def _fit(path, sample, kind, **kw):
    with open_session(path) as s:
        flat = [c.name for c in s.captures(kind="white")][-1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fit_session(str(path), model="mc", settings=dict(SAMPLE_OPTICS[kind]), flat_capture=flat,
                           samples=[sample], **kw)


def _record(path, entry):
    with open_session(path) as s:
        found = s.analysis(fit_path(entry["capture"], entry["channel"], "mc"))
        assert found is not None
        return found


def test_skin_takes_its_texture_covariance_and_phantoms_do_not(session):
    out = _fit(session, "skin", "skin")
    (entry,) = out["fitted"]
    arrays, attrs = _record(session, entry)
    assert attrs["covariance"] == "full"
    K = np.asarray(arrays["texture_rel_cov"])
    m = np.asarray(arrays["r_mm"]).size
    assert K.shape == (m, m)
    d = np.sqrt(np.diag(K))
    assert np.min(np.diag(K, 1)[:5] / (d[:5] * d[1:6])) > 0.8  # inner neighbours lie under the same spots
    share = np.asarray(arrays["value"]) ** 2 * np.diag(K) / np.asarray(arrays["sigma"]) ** 2
    assert share.max() > 4.0  # the texture dominates the pixel scatter somewhere (docs: 10-65 on this world)

    ph = _fit(session, "phantom_0.5", "phantom")
    (pe,) = ph["fitted"]
    arrays, attrs = _record(session, pe)
    assert attrs["covariance"] == "diagonal" and "texture_rel_cov" not in arrays
    # "auto" on a phantom is "off": the same fingerprint, so an "off" run finds the fit made and skips it
    again = _fit(session, "phantom_0.5", "phantom", texture="off")
    assert not again["fitted"] and len(again["skipped"]) == 1
    # "on": another fingerprint (refitted), the full covariance (here the mc model's tridiagonal one)
    on = _fit(session, "phantom_0.5", "phantom", texture="on")
    (oe,) = on["fitted"]
    assert _record(session, oe)[1]["covariance"] == "full"
    med_diag, med_full = pe["params"]["mua"]["median"], oe["params"]["mua"]["median"]
    assert med_full == pytest.approx(med_diag, rel=0.05)


def test_a_wrong_texture_mode_is_refused(session):
    with pytest.raises(InputError, match="texture"):
        _fit(session, "skin", "skin", texture="yes")


def test_a_skin_fit_made_with_another_texture_likelihood_is_refitted(session, monkeypatch):
    """The texture's estimate and scaling enter the fingerprint (labrig.psf_archive.TEXTURE_LIKELIHOOD): a skin fit
    stored under the likelihood before 2026-12-25 (residuals' autocovariance, scaled by the data) is refitted, not
    skipped as if it were this likelihood's; one made with the same likelihood is skipped."""
    import labrig.psf_archive as pa

    _fit(session, "skin", "skin")  # made (or found) under today's likelihood
    again = _fit(session, "skin", "skin")
    assert not again["fitted"] and len(again["skipped"]) == 1
    monkeypatch.setattr(pa, "TEXTURE_LIKELIHOOD", "residuals' autocovariance, data-scaled")
    other = _fit(session, "skin", "skin")
    assert len(other["fitted"]) == 1 and not other["skipped"]
