"""The simulated testbed: a physics digital twin of the chamber behind the device interfaces.

``World`` holds the room (``room``), its steady air flow (``flow``), particle transport
(``transport``), the cough emulator's puffs (``sources``), aerosol losses (``aerosol``) and
the SPS30 measurement model (``sps30``); ``trial.run_trial`` runs one trial on it.
"""

from .world import SimError, World

__all__ = ["SimError", "World"]
