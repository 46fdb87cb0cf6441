"""The simulated testbed: a physics digital twin of the chamber behind the device interfaces.

``World`` holds the room (``room``), its steady air flow (``flow``), particle transport
(``transport``), the cough emulator's puffs (``sources``), aerosol losses (``aerosol``) and
the SPS30 measurement model (``sps30``); ``trial.run_trial`` runs one trial on it.

The twin itself needs scipy (the ``[lab]`` extra). ``World`` and ``SimError`` are imported on
first use, so the light modules here (``aerosol``, ``twin``, ``emulators``) load without it:
checking a testbed file on a node needs them, not the physics.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .world import SimError, World

__all__ = ["SimError", "World"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from . import world

        return getattr(world, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
