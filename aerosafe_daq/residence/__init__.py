"""Residence-time analysis: baselines, time to baseline, decay rates, CADR."""

from .decay import DecayFit, fit_decay

__all__ = ["DecayFit", "fit_decay"]
