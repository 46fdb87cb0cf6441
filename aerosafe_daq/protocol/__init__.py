"""Protocol language: YAML files in, a checked and expanded :class:`Plan` out.

>>> from aerosafe_daq.protocol import load_protocol
>>> plan = load_protocol("protocols/quickstart.yaml")   # raises ProtocolError listing problems
>>> [t.cough_cell for t in plan.trials]
"""

from .estimate import Estimate, estimate
from .loader import load_profile, load_protocol, load_testbed
from .plan import AcState, CoughSequence, Plan, Prompt, PurifierState, SettleRule, Trial

__all__ = ["AcState", "CoughSequence", "Estimate", "Plan", "Prompt", "PurifierState",
           "SettleRule", "Trial", "estimate", "load_profile", "load_protocol", "load_testbed"]
