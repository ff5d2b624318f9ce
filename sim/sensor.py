"""The camera sensor model: photons to electrons to counts, with shot, dark and read noise.

Forward model per pixel i of Bayer channel c(i) (EMVA 1288 linear camera model, Release 4.0, §2):

    mu_e   = QE_c * v_i * p_i * Phi_i * t + I_dark,i * t    electrons (v_i: vignetting, p_i: PRNU,
                                                             Phi_i: photons/s, I_dark,i: dark current)
    n_e    ~ Poisson(mu_e), then min(n_e, full_well)         shot noise (signal and dark), saturation
    y      = (n_e + sigma_read * z) / K + black             K = e_per_count / gain  (electrons per count)
    counts = clip(round(y), 0, 2**bits - 1)                   quantization and ADC clipping

so that, below saturation, mean and variance of the counts obey the photon-transfer relation
var = (mean - black) / K + sigma_read^2 / K^2 + 1/12 (EMVA 1288 Release 4.0 §2.2, with the quantization term).

Shot noise is drawn exactly (Poisson) where mu_e < :data:`GAUSSIAN_ABOVE_E` and from the normal
approximation N(mu_e, mu_e) above (same mean and variance; skewness 1/sqrt(mu_e) < 3 %), which is several
times faster than numpy's Poisson sampler for the bright pixels of a 3-megapixel frame.
"""

from __future__ import annotations

import numpy as np

from labrig.analysis.bayer import channel_map
from labrig.errors import ConfigError, InputError
from labrig.sim.config import SensorConfig

#: Mean electron count above which shot noise uses the normal approximation of the Poisson law.
GAUSSIAN_ABOVE_E = 1000.0

class Sensor:
    """A Bayer sensor built from a :class:`~labrig.sim.config.SensorConfig`.

    Parameters
    ----------
    config : SensorConfig
    seed : int
        Seed of the sensor's fixed patterns (PRNU, DSNU, hot pixels): stream ``SeedSequence([seed,
        FIXED_PATTERN_STREAM])``, the same for every frame.

    Attributes
    ----------
    channels : (H, W) int8
        Channel index (0 = R, 1 = G, 2 = B) of each pixel.
    response : (H, W) float32
        Electrons per photon of each pixel: quantum efficiency of its channel times vignetting (times the
        PRNU pattern).
    dark : float or (H, W) float32
        Dark current per pixel, electrons per second (an array when DSNU or hot pixels are on).
    """

    FIXED_PATTERN_STREAM = 0x5E45  # distinct from frame indices' streams ([seed, i]) by its length-2 tail

    def __init__(self, config: SensorConfig, *, seed: int = 0) -> None:
        self.config = config
        self.channels = channel_map(config.bayer, config.shape)
        response = np.asarray(config.qe, dtype=np.float32)[self.channels] * self.vignetting()
        self.dark: float | np.ndarray = float(config.dark_current_e_per_s)
        fpn = config.prnu > 0 or config.dsnu > 0 or config.hot_pixel_fraction > 0
        if fpn:
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), self.FIXED_PATTERN_STREAM, 1]))
            if config.prnu > 0:
                response = response * np.clip(1.0 + config.prnu * rng.standard_normal(config.shape), 0.0, None)
            if config.dsnu > 0 or config.hot_pixel_fraction > 0:
                dark = config.dark_current_e_per_s * np.clip(
                    1.0 + config.dsnu * rng.standard_normal(config.shape), 0.0, None)
                if config.hot_pixel_fraction > 0:
                    hot = rng.random(config.shape) < config.hot_pixel_fraction
                    dark[hot] = config.dark_current_e_per_s * config.hot_pixel_factor
                self.dark = dark.astype(np.float32)
        self.response = response.astype(np.float32, copy=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.config.shape

    def vignetting(self) -> np.ndarray:
        """Relative illumination v(r) = (1 + s (r/r_corner)^2)^-2 (cos^4 law, tan^2 = s (r/r_c)^2), (H, W)."""
        h, w = self.config.shape
        s = self.config.vignetting
        scale = s / ((h - 1) ** 2 / 4.0 + (w - 1) ** 2 / 4.0)
        y = (np.arange(h, dtype=np.float64) - (h - 1) / 2.0) ** 2 * scale
        x = (np.arange(w, dtype=np.float64) - (w - 1) / 2.0) ** 2 * scale
        v = np.add.outer(y.astype(np.float32), x.astype(np.float32))  # s (r / r_corner)^2, float32
        v += np.float32(1.0)
        np.reciprocal(v, out=v)
        v *= v  # (1 + s rr)^-2 without a float64 power over the frame
        return v

    def system_gain(self, gain: float) -> float:
        """Electrons per count K at analog gain ``gain``."""
        return self.config.e_per_count / self._check_gain(gain)

    def _check_gain(self, gain: float) -> float:
        g = float(gain)
        if not np.isfinite(g) or g <= 0:
            raise ConfigError(f"gain must be a finite number > 0, got {gain!r}")
        return g

    def _check_inputs(self, photon_rate: np.ndarray | None, exposure_s: float) -> np.ndarray | None:
        t = float(exposure_s)
        if not np.isfinite(t) or t < 0:
            raise ConfigError(f"exposure_s must be a finite number >= 0 s, got {exposure_s!r}")
        if photon_rate is None:
            return None
        a = np.asarray(photon_rate)
        if a.shape != self.shape:
            raise InputError(f"photon rate has shape {a.shape}, the sensor is {self.shape}; render at the "
                             "sensor's size", name="photon_rate")
        lo, hi = (float(a.min()), float(a.max())) if a.size else (0.0, 0.0)  # NaN propagates into both
        if not (lo >= 0 and np.isfinite(hi)):
            raise InputError("photon rate must be finite and >= 0 photons/s everywhere", name="photon_rate")
        return a

    def mean_electrons(self, photon_rate: np.ndarray | None, exposure_s: float) -> np.ndarray:
        """Expected electrons per pixel (signal plus dark current), before saturation, float32 (H, W).

        Parameters
        ----------
        photon_rate : (H, W) photons per second reaching each pixel (in its own band), or None for none.
        exposure_s : exposure time in seconds.
        """
        rate = self._check_inputs(photon_rate, exposure_s)
        t = float(exposure_s)
        dark = self.dark * np.float32(t) if isinstance(self.dark, np.ndarray) else np.float32(self.dark * t)
        if rate is None:
            return np.broadcast_to(dark, self.shape).astype(np.float32)
        mu = np.multiply(rate, self.response, dtype=np.float32)  # float32(rate) * response
        mu *= np.float32(t)
        mu += dark
        return mu

    def expected_counts(self, photon_rate: np.ndarray | None, exposure_s: float, gain: float) -> np.ndarray:
        """Noise-free counts: black + min(mu_e, full well) / K, clipped to [0, white level]; float64 (H, W).

        (The mean of clipped noisy counts differs from this only within a few sigma of the clip levels.)
        """
        k = self.system_gain(gain)
        mu = np.minimum(self.mean_electrons(photon_rate, exposure_s).astype(np.float64),
                        self.config.full_well_e)
        return np.clip(mu / k + self.config.black_level, 0.0, self.config.white_level)

    def expose(self, photon_rate: np.ndarray | None, exposure_s: float, gain: float, *,
               rng: np.random.Generator) -> np.ndarray:
        """One noisy frame: (H, W) uint16 counts (module docstring model).

        Parameters
        ----------
        photon_rate : (H, W) photons/s per pixel in its band, or None (dark frame).
        exposure_s : seconds.
        gain : analog gain factor.
        rng : numpy Generator (the frame's seeded stream).
        """
        cfg = self.config
        k = self.system_gain(gain)
        mu = self.mean_electrons(photon_rate, exposure_s)
        electrons = np.empty(mu.shape, dtype=np.float32)
        bright = mu >= GAUSSIAN_ABOVE_E
        n_bright = int(np.count_nonzero(bright))
        if n_bright == mu.size:
            np.sqrt(mu, out=electrons)
            electrons *= rng.standard_normal(mu.shape, dtype=np.float32)
            electrons += mu
        elif n_bright == 0:
            electrons[...] = rng.poisson(mu)
        else:
            mb = mu[bright]
            z = rng.standard_normal(mb.shape, dtype=np.float32)
            z *= np.sqrt(mb)
            z += mb
            electrons[bright] = z
            dim = ~bright
            electrons[dim] = rng.poisson(mu[dim])
        np.minimum(electrons, np.float32(cfg.full_well_e), out=electrons)
        if cfg.read_noise_e > 0:
            z = rng.standard_normal(mu.shape, dtype=np.float32)
            z *= np.float32(cfg.read_noise_e)
            electrons += z
        electrons *= np.float32(1.0 / k)
        electrons += np.float32(cfg.black_level)
        np.rint(electrons, out=electrons)
        np.clip(electrons, 0.0, float(cfg.white_level), out=electrons)
        return electrons.astype(np.uint16)

    def flat(self, photons_per_s: tuple[float, float, float]) -> np.ndarray:
        """A uniform photon-rate image with ``photons_per_s`` (R, G, B) at the pixels of each channel."""
        vals = np.asarray(photons_per_s, dtype=np.float64)
        if vals.shape != (3,) or not np.all(np.isfinite(vals)) or np.any(vals < 0):
            raise InputError(f"photons_per_s must be three finite numbers >= 0, got {photons_per_s!r}",
                             name="photons_per_s")
        return vals[self.channels].astype(np.float32)
