"""What the model tests share: the chamber's grid as a model sees it, and compartment rates
that synthetic trials are made from (known, so a fit can be checked against them)."""

from __future__ import annotations

from aerosafe_daq.models import GridSpec

GRID = GridSpec(testbed="chamber-3x3", rows=3, cols=3, volume_m3=21.6, cell_volume_m3=2.4,
                ac_locations=("east", "north"), ac_fans_m3_h={"low": 250.0, "high": 400.0},
                purifier_cadr_m3_h={1: 66.8, 2: 116.9, 3: 167.0}, room_m=(3.0, 3.0, 2.4),
                ac_positions_m={"north": (1.5, 2.85), "east": (2.85, 1.5)},
                ac_directions={"north": "S", "east": "W"}, default_ac_location="north")
RATES = {"exchange_per_s": {"off": 0.004, "low": 0.01, "high": 0.02},
         "loss_per_s": {"off": 0.004, "low": 0.006, "high": 0.008}, "jet_gain": 2.0,
         "volatile_share": 0.6, "evaporation_per_s": 0.05, "source_share": 0.35,
         "source_mass": 2.0}
