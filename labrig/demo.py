"""Alias of :mod:`labrig.ui.demo` (the whole method on the simulated rig), kept for the path people use."""

from labrig.psf_archive import fit_rows, fitted_specs
from labrig.ui.demo import DemoResult, run_demo

__all__ = ["DemoResult", "fit_rows", "fitted_specs", "run_demo"]
