"""The edit's per-pixel uncertainty from the PSF posterior (analysis/edit_uncertainty.py) against full
posterior draws: the linearization must give the spread the draws give."""

from __future__ import annotations

import numpy as np
import pytest

from labrig.analysis.edit_uncertainty import log_covariance, result_sd
from labrig.analysis.skin_edit import edit_skin
from labrig.analysis.translucency import B_DEFAULT, PSFSpec, parse_psf_spec
from labrig.errors import InputError

SKIN1 = parse_psf_spec("dipole:mua=0.032,0.17,0.48:musp=0.74,0.88,1.01")


def _scene():
    rng = np.random.default_rng(3)
    h, w = 64, 80
    c = 0.6 + 0.15 * rng.standard_normal((h, w, 3)).cumsum(axis=0) / 8
    return np.exp(-c @ B_DEFAULT.T)


@pytest.mark.parametrize("scale", [2.0, 0.7])
def test_linearized_sd_matches_posterior_draws(scale):
    img = _scene()
    weight = np.ones(img.shape[:2])

    def run(s, t):
        return edit_skin(img, weight, s, t, 0.1, basis=B_DEFAULT, density_noise=0.003).image

    sd_m, sd_s, rho = 0.06, 0.04, -0.7  # log-space posterior widths, correlated as mua and musp are
    cov = np.array([[sd_m**2, rho * sd_m * sd_s], [rho * sd_m * sd_s, sd_s**2]])
    sd, base = result_sd(run, SKIN1, [cov] * 3, lambda s: s.scaled(scale))
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(60):
        z = rng.multivariate_normal(np.zeros(2), cov, size=3)  # one draw per channel
        theta = tuple(tuple(v * np.exp(z[k][i]) for i, v in enumerate(t)) for k, t in enumerate(SKIN1.theta))
        s = PSFSpec(SKIN1.model, theta, SKIN1.settings)
        draws.append(run(s, s.scaled(scale)))
    sd_draws = np.std(np.stack(draws), axis=0, ddof=1)
    inner = (slice(8, -8), slice(8, -8))
    ratio = np.median(sd[inner]) / np.median(sd_draws[inner])
    assert 0.8 < ratio < 1.25  # 60 draws estimate a sd to about 9 %
    corr = np.corrcoef(sd[inner].ravel(), sd_draws[inner].ravel())[0, 1]
    assert corr > 0.8  # and where: the same pixels are uncertain
    assert np.all(np.isfinite(base)) and np.median(sd) > 0


def test_log_covariance_and_bad_input():
    rng = np.random.default_rng(1)
    z = rng.multivariate_normal([np.log(0.03), np.log(0.9)], [[0.01, -0.004], [-0.004, 0.0025]], size=20000)
    chain = np.column_stack([np.exp(z), rng.normal(size=20000)])
    cov = log_covariance(chain, ["mua", "musp", "jitter"], ["mua", "musp"])
    np.testing.assert_allclose(cov, [[0.01, -0.004], [-0.004, 0.0025]], atol=4e-4)
    with pytest.raises(InputError, match="no parameter"):
        log_covariance(chain, ["mua", "musp", "jitter"], ["sigma_mm"])
    with pytest.raises(InputError, match="covariance"):
        result_sd(lambda s, t: np.zeros((4, 4, 3)), SKIN1, [np.eye(3)] * 3, lambda s: s)


def test_cli_writes_the_uncertainty_map_from_the_sessions_chains(tmp_path, capsys):
    from labrig.imageio import read_image, write_image
    from labrig.session import create_session
    from labrig.ui.cli import main

    path = tmp_path / "fits.h5"
    s = create_session(path, protocol="t", protocol_text="", operator="t", rig_toml="", steps=["psf"])
    s.add_sample("skin", "subject")
    s.begin_step("psf")
    name = s.add_capture("psf", np.zeros((1, 8, 8), np.uint16), {"exposure_s": [0.1], "gain": [1.0],
                         "timestamp": [0.0], "black_level": [0.0], "white_level": [4095.0]}, sample="skin",
                         step="psf", attrs={"bayer": "RGGB", "pixel_mm": 0.05})
    s.finish_step("psf")
    rng = np.random.default_rng(2)
    for k, ch in enumerate("RGB"):
        med = SKIN1.theta[k]
        chain = np.column_stack([med[0] * np.exp(0.05 * rng.standard_normal(2000)),
                                 med[1] * np.exp(0.03 * rng.standard_normal(2000)), rng.normal(size=2000)])
        s.write_analysis(f"psf/{name}/{ch}/dipole", {"r_mm": np.arange(3.0), "chain": chain},
                         {"model": "dipole", "param_names": ["mua", "musp", "jitter"], "settings_json": "{}",
                          "mua_median": med[0], "musp_median": med[1]}, sources=[name], fingerprint=f"f{ch}")
    s.close()
    img = tmp_path / "skin.tif"
    write_image(img, _scene(), pixel_mm=0.1)
    args = ["translucency", str(img), "-o", str(tmp_path / "o.tif"), "--source-psf", f"{path}:skin", "--scale", "2",
            "--mask", str(tmp_path / "m.png"), "--uncertainty", "--components", str(tmp_path / "c")]
    write_image(tmp_path / "m.png", np.ones(_scene().shape), encoding="srgb8")
    assert main(args) == 0
    assert "uncertainty (from the source PSF's posterior): median" in capsys.readouterr().out
    sd = read_image(tmp_path / "c" / "uncertainty.tif").rgb
    assert sd.shape == _scene().shape and np.median(sd) > 0
    inline = ["translucency", str(img), "-o", str(tmp_path / "p.tif"), "--source-psf", SKIN1.to_text(), "--scale",
              "2", "--uncertainty"]
    assert main(inline) == 1
    assert "SESSION.h5:SAMPLE" in capsys.readouterr().err
