"""Find serial devices: the ports pyserial sees, and which of them answer as an SPS30."""

from __future__ import annotations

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
    """``"SPS30 <serial>"`` if an SPS30 answers on ``port`` (product type 00080000), else ``""``."""
    try:
        from ..devices.sps30 import probe_product
    except ImportError:
        return ""
    try:
        product, serial = probe_product(port, timeout_s)
    except Exception:  # noqa: BLE001 - anything on an unknown port just means "not an SPS30"
        return ""
    return f"SPS30 {serial}" if product.startswith("0008") else ""
