"""AeroSafe DAQ: cough-aerosol experiments on a robotic testbed, from protocol to placement.

The flow, one stage per sub-package: ``protocol`` (YAML -> Plan), ``devices`` (real and
simulated hardware), ``orchestrator`` (the engine), ``recording`` (MCAP + Parquet),
``residence`` (MRT), ``models``, ``placement``, ``audio``, ``viz``; ``cli`` is the
``aerosafe`` command.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("aerosafe-daq")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
