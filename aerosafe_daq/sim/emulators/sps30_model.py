"""The SPS30 itself, apart from any wire: modes, registers, one new reading per interval, and
where its values come from (a callable such as a sim World's sensor, or a replayed log).

Shared by the SHDLC (UART) and the I2C emulators.
"""

from __future__ import annotations

import csv
import io
import random
import struct
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from ...clock import Clock, RealClock
from ...datatypes import PM_FIELDS
from ...errors import AerosafeError

Values = tuple[float, ...]
"""The ten SPS30 outputs in ``PM_FIELDS`` order (ug/m3, #/cm3, um)."""
Source = Callable[[], Mapping[str, float] | Sequence[float]]

PRODUCT_TYPE = "00080000"
CSV_COLUMNS = ("mPM1.0", "mPM2.5", "mPM4.0", "mPM10", "nPM0.5", "nPM1.0", "nPM2.5", "nPM4.0",
               "nPM10", "typical")
EDF_PREFIXES = ("MassConc_1p0", "MassConc_2p5", "MassConc_4p0", "MassConc_10p", "NumbConc_0p5",
                "NumbConc_1p0", "NumbConc_2p5", "NumbConc_4p0", "NumbConc_10p", "TypPartSize")
BACKGROUND: Values = (2.4, 3.0, 3.1, 3.1, 16.0, 19.5, 20.0, 20.1, 20.1, 0.55)
FAN_CLEANING_S = 10.0
ERROR_BITS = (1 << 21) | (1 << 5) | (1 << 4)  # fan speed, laser, fan: the state byte's bit 7
IDLE, MEASURING, SLEEP = "idle", "measuring", "sleep"

class EmulatorError(AerosafeError, ValueError):
    """An emulator cannot start: a log to replay that cannot be read, a bad count."""


# ---- where the values come from --------------------------------------------------------------
def read_log(path: Path) -> tuple[list[Values], str]:
    """The readings of a logged SPS30 run and the sensor's serial, where the file names one.

    CSV: the robwiss columns (``mPM1.0 ... typical``); their typical size is in nm (the log
    used the uint16 output format) and is converted to um. EDF: Sensirion ControlCenter.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise EmulatorError(f"cannot read log {path}: {exc.strerror}") from None
    if path.suffix.lower() == ".edf" or text.startswith("# EdfVersion"):
        return _read_edf(path, text), _edf_serial(text)
    return _read_csv(path, text), ""


def _read_csv(path: Path, text: str) -> list[Values]:
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in CSV_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise EmulatorError(f"{path}:1: no column {', '.join(missing)}: a CSV log needs "
                            f"{', '.join(CSV_COLUMNS)}")
    rows = [_numbers(path, line, [record[c] for c in CSV_COLUMNS])
            for line, record in enumerate(reader, start=2)]
    # No particle's typical size is 20 um: larger numbers are nm from the uint16 format.
    if rows and max(row[9] for row in rows) > 20:
        rows = [row[:9] + (row[9] / 1000.0,) for row in rows]
    return rows


def _read_edf(path: Path, text: str) -> list[Values]:
    table = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.startswith("#")]
    if not table:
        raise EmulatorError(f"{path}: no table after the '#' header lines")
    header = table[0][1].split("\t")
    columns = []
    for prefix in EDF_PREFIXES:
        found = [i for i, name in enumerate(header) if name.startswith(prefix)]
        if not found:
            raise EmulatorError(f"{path}:{table[0][0]}: no {prefix}_* column in the EDF table")
        columns.append(found[0])
    rows = []
    for line, row in table[1:]:
        cells = row.split("\t")
        rows.append(_numbers(path, line, [cells[i] if i < len(cells) else "" for i in columns]))
    return rows


def _edf_serial(text: str) -> str:
    for line in text.splitlines():
        if line.startswith("# SensorId="):
            return line.partition("=")[2].strip()
    return ""


def _numbers(path: Path, line: int, cells: list) -> Values:
    try:
        return tuple(float(cell) for cell in cells)
    except (TypeError, ValueError):
        raise EmulatorError(f"{path}:{line}: a value is not a number: {cells}") from None


class LogReplay:
    """Replays a logged run: each new reading the emulated sensor makes is the next row."""

    def __init__(self, path: Path, loop: bool = True):
        self.path = Path(path)
        self.rows, self.serial = read_log(self.path)
        if not self.rows:
            raise EmulatorError(f"{self.path}: no readings to replay")
        self.loop = loop
        self.index = 0

    def __call__(self) -> Values:
        if self.index >= len(self.rows):
            if not self.loop:
                return self.rows[-1]  # a finished log holds its last reading
            self.index = 0
        self.index += 1
        return self.rows[self.index - 1]


def steady_background(seed: int = 0) -> Source:
    """Room air of about 3 ug/m3 PM2.5 with a few per cent of scatter."""
    rng = random.Random(seed)

    def reading() -> Values:
        scale = max(0.0, rng.gauss(1.0, 0.05))
        return tuple(round(v * scale, 3) for v in BACKGROUND[:9]) + (BACKGROUND[9],)
    return reading


def as_values(reading: Mapping[str, float] | Sequence[float]) -> Values:
    """A source's reading (a dict with the ``PM_FIELDS`` keys, or ten numbers) as ``Values``."""
    if isinstance(reading, Mapping):
        return tuple(float(reading[name]) for name in PM_FIELDS)
    values = tuple(float(v) for v in reading)
    if len(values) != len(PM_FIELDS):
        raise EmulatorError(f"a reading has {len(values)} values, an SPS30 gives 10")
    return values


# ---- the sensor ------------------------------------------------------------------------------
class Sps30Model:
    """The sensor behind either interface: its mode, its readings and its registers."""

    def __init__(self, source: Source | None = None, *, serial: str = "EMU0000000000001",
                 firmware: tuple[int, int] = (2, 2), interval_s: float = 1.0,
                 clock: Clock | None = None):
        self.source = source or steady_background()
        self.serial, self.firmware = serial, firmware
        self.interval_s = interval_s
        self.clock = clock or RealClock()
        self.auto_clean_interval_s = 604800
        self.fan_cleanings = 0
        self.last_values: Values | None = None
        self.power_on()

    def power_on(self) -> None:
        """The state after power-up or a reset: idle, status register cleared."""
        self.mode, self.uint16 = IDLE, False
        self.status_register = 0
        self._start_ns, self._tick = 0, 0
        self.cleaning_until_ns = 0

    def start(self, uint16: bool) -> bool:
        if self.mode != IDLE:
            return False
        self.mode, self.uint16 = MEASURING, uint16
        self._start_ns, self._tick = self.clock.monotonic_ns(), 0
        return True

    def stop(self) -> bool:
        if self.mode != MEASURING:
            return False
        self.mode = IDLE
        return True

    def _due_tick(self) -> int:
        return int((self.clock.monotonic_ns() - self._start_ns) // (self.interval_s * 1e9))

    def data_ready(self) -> bool:
        """A reading has been made since the last one was taken (first one ``interval_s``
        after the start, as the real sensor's first one comes after about a second)."""
        if self.mode != MEASURING:
            return False
        return self.interval_s <= 0 or self._due_tick() > self._tick

    def take_reading(self) -> Values | None:
        if not self.data_ready():
            return None
        if self.interval_s > 0:
            self._tick = self._due_tick()
        self.last_values = as_values(self.source())
        return self.last_values

    def clean(self) -> bool:
        if self.mode != MEASURING:
            return False
        self.fan_cleanings += 1
        self.cleaning_until_ns = self.clock.monotonic_ns() + int(FAN_CLEANING_S * 1e9)
        return True

    def sleep(self) -> bool:
        if self.mode != IDLE:
            return False
        self.mode = SLEEP
        return True

    def read_status(self, clear: bool) -> int:
        status = self.status_register
        if clear:
            self.status_register = 0
        return status

    def pack_values(self, values: Values) -> bytes:
        """Big-endian floats, or uint16 (ug/m3, #/cm3, typical size in nm) as started."""
        if not self.uint16:
            return struct.pack(">10f", *values)
        words = [*values[:9], values[9] * 1000.0]
        return struct.pack(">10H", *(min(max(round(v), 0), 0xFFFF) for v in words))


# ---- SHDLC framing, the device's side --------------------------------------------------------
