"""The built-in placement model: compartment rates fitted on the simulated corpus of chamber-3x3.

Fitted with ``models.make("compartment", tail_scale=3e-4).fit(load_trials("corpus/grid-sweep"))``
(the 108 purifier-off trials of the 396-trial grid sweep, PM2.5, 10 s steps to 900 s; differential
evolution seed 0) and written down here so that ``aerosafe run`` can place a purifier with no
trained run folder at hand. The purifier's CADR is not fitted: it comes from the run's device
profile through the grid. For another testbed, or real data, train one and pass
``--placement-model``.
"""

from __future__ import annotations

import numpy as np

from ..models.compartment import CompartmentModel
from ..models.data import GridSpec, Normalization

TESTBED = "chamber-3x3"
SCALE_UG_M3 = 4823.36
"""The corpus' normalization (the 99th percentile of the trials' peak excess, PM2.5)."""
RATES = {
    "exchange_per_s": {"off": 0.0030301693140071207, "low": 0.002405165929808274,
                       "high": 0.0021173909143657028},
    "loss_per_s": {"off": 0.02062982705398078, "low": 0.023130901807826152,
                   "high": 0.02348429058766426},
    "jet_gain": 1.6055466933673501, "volatile_share": 0.7314824028747785,
    "evaporation_per_s": 0.07523046374570758, "source_share": 0.11524681737914888,
    "source_mass": 0.17913501802726323,
}
HYPER = {"tail_scale": 3e-4}


def build(grid: GridSpec) -> CompartmentModel:
    """The model on ``grid`` (the run's testbed and purifier), on the 10 s, 900 s time base."""
    model = CompartmentModel.from_rates(grid, RATES, t_s=np.arange(0.0, 905.0, 10.0),
                                        norm=Normalization("pm2_5", SCALE_UG_M3), **HYPER)
    model.training_ = {"sessions": ["grid-sweep"], "n_trials": 396, "built_in": True}
    return model
