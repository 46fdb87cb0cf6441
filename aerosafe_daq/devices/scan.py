"""Find serial devices: the ports pyserial sees, and which of them answer as an SPS30."""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator

from ..devices.base import DeviceError
from ..errors import AerosafeError


def scan_serial(probe_timeout_s: float = 0.5) -> list[dict[str, str]]:
    """Every serial port with its description, and ``SPS30 <serial>`` where one answers."""
    try:
        from serial.tools import list_ports
    except ImportError:
        raise AerosafeError("scanning ports needs pyserial: pip install 'aerosafe-daq[hw]'") \
            from None
    found = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        found.append({"port": port.device, "description": port.description or "",
                      "hwid": port.hwid or "", "device": identify(port.device, probe_timeout_s)})
    return found


def identify(port: str, timeout_s: float = 0.5) -> str:
    """``"SPS30 <serial>"`` if an SPS30 answers on ``port`` (product type 00080000), else what
    the port did in a few words (``"no SPS30 answered"``, ``"cannot open: ..."``).

    The driver's own log lines (a timeout warning per silent port) are kept off stderr: the
    table says per port what happened.
    """
    try:
        from ..devices.sps30 import probe_product
    except ImportError:
        return ""
    with _quiet_logging():
        try:
            product, serial = probe_product(port, timeout_s)
        except TimeoutError:
            return "no SPS30 answered"
        except DeviceError as exc:  # busy, no permission, not a serial port, gone
            if "in use" in str(exc):
                return "in use by another program"
            inner = exc.__context__  # the OSError, raised from None
            return f"cannot open ({getattr(inner, 'strerror', None) or inner or exc})"
        except Exception:  # noqa: BLE001 - anything on an unknown port just means "not an SPS30"
            return "no SPS30 answered"
    return f"SPS30 {serial}" if product.startswith("0008") else f"not an SPS30 ({product})"


@contextlib.contextmanager
def _quiet_logging() -> Iterator[None]:
    """Drop every log record short of CRITICAL while a port is probed."""
    before = logging.root.manager.disable
    logging.disable(logging.ERROR)
    try:
        yield
    finally:
        logging.disable(before)
