"""The demo's section 5: the Monte Carlo numerical phantoms, run to a stated error in a process of their
own alongside the other stages."""

from __future__ import annotations

from typing import Any

from labrig.ui.demo_fits import fit_worker_init

# ----------------------------------------------------------------------------------------------------------
# 5. Monte Carlo ground truth, and the end


#: The Monte Carlo section's stated target: the median relative standard error of the pixels of each image's
#: profile across the cuts (the images are averaged along them), reached in rounds of 10 000 photons (16 batches
#: of 625), at most 200 000; each PSF gets 50 000 photons (its transfer integrates all its radial bins).
MC_TARGET_ERROR = 0.05
MC_MAX_PHOTONS = 200_000
MC_BATCH_PHOTONS = 625
MC_PSF_PHOTONS = 50_000


def monte_carlo(seed: int) -> Any:
    """The Monte Carlo section's experiment (:func:`labrig.sim.mc_experiment.run_experiment`) to
    :data:`MC_TARGET_ERROR`."""
    from labrig.sim.mc_experiment import run_experiment

    return run_experiment(seed=seed, photons=MC_MAX_PHOTONS, psf_photons=MC_PSF_PHOTONS,
                          target_error=MC_TARGET_ERROR, batch_photons=MC_BATCH_PHOTONS)


class Alongside:
    """A call running in a process of its own (:func:`start_monte_carlo`): :meth:`result` waits for it,
    :meth:`stop` ends the process (where the demo stops before it needs the result)."""

    def __init__(self, func: Any, *args: Any) -> None:
        import multiprocessing

        # spawn, not fork: a fresh process whatever threads this one has started
        self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=fit_worker_init)
        self._async = self._pool.apply_async(func, args)
        self._pool.close()  # no more work: the process ends when its one call is done

    def result(self) -> Any:
        out = self._async.get()
        self._pool.join()
        return out

    def stop(self) -> None:
        self._pool.terminate()
        self._pool.join()


def start_monte_carlo(seed: int) -> Alongside | None:
    """:func:`monte_carlo` started in a process of its own with one numba thread, so it uses the core the
    capture and the single-threaded stages leave idle; None where the simulator is not installed. Its images
    depend on the seeds and batches, not on the threads."""
    import importlib.util

    if importlib.util.find_spec("numba") is None:
        return None
    return Alongside(monte_carlo, seed)


def report_monte_carlo(rep: Any, *, seed: int, pending: Any = None) -> float | None:
    """Section 5: the numerical phantoms (labrig.ui.phantoms_report) to :data:`MC_TARGET_ERROR` (from
    ``pending``, a future of :func:`start_monte_carlo`, where given), or why they were not run: the
    experiment's own seconds, or None."""
    try:
        from labrig.ui.phantoms_report import report_section

        res = pending.result() if pending is not None else monte_carlo(seed)
        report_section(rep, result=res)
        return float(res.seconds)
    except ImportError as err:
        rep.text(f"Monte Carlo numerical phantoms not run: {err}")
        return None


