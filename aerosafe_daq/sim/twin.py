"""The twin's free parameters: what a calibration may change, with its bounds and meaning.

A room's twin is its testbed file (geometry, devices' flows, sensors) plus these numbers,
which no datasheet gives and a lab's own recordings decide. The defaults are physical priors
(REFERENCE section 7); ``aerosafe sim calibrate`` fits them and writes a calibration file
that every consumer of the simulator takes (:func:`load_calibration`):

.. code-block:: yaml

    # calibration.yaml
    testbed: office
    parameters: {natural_mixing_m_s: 0.041, jet_mixing: 0.62, ...}
    sensor_gains: {s00: 1.04, s01: 0.97}

None of them changes the flow field or the transport matrix, so the matrices of a
configuration are built once whatever a calibration tries.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from ..errors import AerosafeError


class CalibrationError(AerosafeError, ValueError):
    """A calibration file that cannot be used."""


@dataclass(frozen=True)
class Parameter:
    name: str
    default: float | None
    low: float
    high: float
    unit: str
    log: bool
    doc: str


PARAMETERS: dict[str, Parameter] = {p.name: p for p in (
    Parameter("natural_mixing_m_s", 0.05, 0.005, 0.3, "m/s", True,
              "Turbulent velocity of the room's air with nothing running (thermal plumes of "
              "people, sensors and walls). Sets how fast room-scale eddies mix it and the "
              "speed at which a cough's puff stops travelling."),
    Parameter("jet_mixing", 0.3, 0.02, 5.0, "", True,
              "Share of the jets' kinetic energy (AC, purifier outlet) that drives "
              "room-scale turbulence, u' = (jet_mixing * epsilon * L)^(1/3); the rest is "
              "spent in the jets' own region. 0.3 puts an AC-stirred room's u' at the "
              "0.1-0.2 m/s of measured indoor air speeds."),
    Parameter("volatile_fraction", None, 0.0, 0.98, "", False,
              "Share of a fresh particle's mass that evaporates (default: the aerosol's)."),
    Parameter("evaporation_s", None, 2.0, 900.0, "s", True,
              "Evaporation time constant of a 1 um particle; it grows as d squared "
              "(default: the aerosol's)."),
    Parameter("deposition_scale", 1.0, 0.2, 5.0, "", True,
              "Multiplies the aerosol's still-air deposition rates."),
    Parameter("deposition_turbulence", 0.5, 0.0, 3.0, "", False,
              "Deposition grows with the room's turbulence: still-air rate times "
              "(1 + deposition_turbulence * u' / 0.1 m/s)."),
    Parameter("ac_filter_efficiency", None, 0.0, 0.9, "", False,
              "Share of the particles the AC's coil and filter take out of the air it draws "
              "in (default: the testbed AC's filter_efficiency, else 0.1, a split unit's "
              "coarse filter and wet coil for sub-micron particles; a mixing fan: 0)."),
    Parameter("ac_fresh_air_fraction", 0.0, 0.0, 1.0, "", False,
              "Share of the AC's flow that is outdoor air (exhausting as much of the room's)."),
    Parameter("cough_reach_scale", 1.0, 0.4, 2.5, "", True,
              "Multiplies the puff's penetration coefficient (the paper's mannequin reaches "
              "2.5 m in still air at 1)."),
    Parameter("source_scale", 1.0, 0.05, 20.0, "", True,
              "Multiplies the aerosol mass a release carries (the fog machine's output)."),
)}


@dataclass(frozen=True)
class TwinParameters:
    """One value per :data:`PARAMETERS` entry (None: the aerosol's own), plus sensor gains."""

    natural_mixing_m_s: float = 0.05
    jet_mixing: float = 0.3
    volatile_fraction: float | None = None
    evaporation_s: float | None = None
    deposition_scale: float = 1.0
    deposition_turbulence: float = 0.5
    ac_filter_efficiency: float | None = None
    ac_fresh_air_fraction: float = 0.0
    cough_reach_scale: float = 1.0
    source_scale: float = 1.0
    sensor_gains: dict[str, float] = field(default_factory=dict, hash=False, compare=False)

    def __post_init__(self) -> None:
        for name, spec in PARAMETERS.items():
            value = getattr(self, name)
            if value is None:
                continue
            if not spec.low <= value <= spec.high:
                raise CalibrationError(f"twin parameter {name} = {value:g} is outside "
                                       f"[{spec.low:g}, {spec.high:g}]")
        for sensor, gain in self.sensor_gains.items():
            if not 0.5 <= gain <= 2:
                raise CalibrationError(f"sensor gain of {sensor} = {gain:g} is outside "
                                       "[0.5, 2]")

    def values(self) -> dict[str, float | None]:
        return {name: getattr(self, name) for name in PARAMETERS}

    def with_values(self, **values) -> TwinParameters:
        return replace(self, **values)

    def to_dict(self) -> dict:
        out = {k: v for k, v in asdict(self).items() if k != "sensor_gains" and v is not None}
        return {"parameters": out, "sensor_gains": dict(self.sensor_gains)}


DEFAULTS = TwinParameters()


@dataclass(frozen=True)
class Variability:
    """Run-to-run spread of a real testbed: what differs between two runs of one condition.

    Drawn afresh at every release (a seeded stream of the world's own, apart from the sensors'
    noise), so repeats of a condition differ and a corpus has the spread a lab sees. Each draw
    holds until the next release. Log-normal factors have median 1.

    - ``release_log_sd``: the fog machine's output per shot (heater state, fluid level).
    - ``mixing_log_sd``: the room's background turbulence (``natural_mixing_m_s``): thermal
      plumes change with the room's and the walls' temperatures from run to run.
    - ``removal_log_sd``: deposition and the AC filter's removal.
    - ``heading_sd_deg``, ``position_sd_m``: the cougher rover's pose error (heading, and
      position along each floor axis).
    """

    release_log_sd: float = 0.0
    mixing_log_sd: float = 0.0
    removal_log_sd: float = 0.0
    heading_sd_deg: float = 0.0
    position_sd_m: float = 0.0

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not 0 <= value <= SPREAD_LIMITS[name]:
                raise CalibrationError(f"{name} = {value:g} is outside "
                                       f"[0, {SPREAD_LIMITS[name]:g}]")

    @property
    def any(self) -> bool:
        return any(asdict(self).values())


SPREAD_LIMITS = {"release_log_sd": 1.5, "mixing_log_sd": 1.5, "removal_log_sd": 1.0,
                 "heading_sd_deg": 45.0, "position_sd_m": 0.5}
NO_SPREAD = Variability()
TESTBED_SPREAD = Variability(release_log_sd=0.2, mixing_log_sd=0.3, removal_log_sd=0.03,
                             heading_sd_deg=5.0, position_sd_m=0.05)
"""A real testbed's spread (docs/simulation.md, Run-to-run spread). ``removal_log_sd`` is
measured: the loss rate of 13 repeated fills of the robwiss chamber with one purifier varies by
2.0 % (sd over mean) and of 5 with another by 4.6 %; the rest are priors, said as such:
a fog machine's shot by 20 %, a still room's turbulence by 30 %, a rover's pose by 5 deg and
5 cm."""
VARIABILITY_PRESETS = {"none": NO_SPREAD, "testbed": TESTBED_SPREAD}


def variability_from(value: str | dict | Variability | None) -> Variability:
    """A preset's name (``none``, ``testbed``), a mapping of :class:`Variability` fields, or
    one; None is no spread. CalibrationError says what is wrong (the caller says where)."""
    if value is None:
        return NO_SPREAD
    if isinstance(value, Variability):
        return value
    if isinstance(value, str):
        if value not in VARIABILITY_PRESETS:
            raise CalibrationError(f"{value!r} is not a preset: write one of "
                                   f"{', '.join(VARIABILITY_PRESETS)} or a mapping of "
                                   f"{', '.join(SPREAD_LIMITS)}")
        return VARIABILITY_PRESETS[value]
    if isinstance(value, dict):
        unknown = set(value) - set(SPREAD_LIMITS)
        if unknown:
            raise CalibrationError(f"unknown key {sorted(unknown)[0]!r} (known: "
                                   f"{', '.join(SPREAD_LIMITS)})")
        try:
            return Variability(**{k: float(v) for k, v in value.items()})
        except (TypeError, ValueError) as exc:
            raise CalibrationError(str(exc)) from None
    raise CalibrationError(f"expected a preset name or a mapping, not "
                           f"{type(value).__name__}")


AC_FILTER_PRIOR = 0.1


def ac_filter_efficiency(params: TwinParameters, testbed) -> float:
    """The AC's coil and filter: the calibration's, else the testbed AC's, else the prior."""
    if params.ac_filter_efficiency is not None:
        return params.ac_filter_efficiency
    unit = testbed.ac
    if unit is not None and unit.filter_efficiency is not None:
        return unit.filter_efficiency
    return AC_FILTER_PRIOR


def save_calibration(path: Path, params: TwinParameters, *, testbed: str,
                     extra: dict | None = None) -> None:
    from ruamel.yaml import YAML

    yaml = YAML()
    yaml.default_flow_style = False
    body = {"testbed": testbed, **_plain(params.to_dict())}
    if extra:
        body.update(_plain(extra))
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    with temporary.open("w") as handle:
        handle.write("# A twin calibration: aerosafe sim trial --calibration FILE, or\n"
                     "# calibration: FILE in a testbed or a profile's sim entries.\n")
        yaml.dump(body, handle)
    temporary.replace(path)


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, float):
        return float(f"{value:.6g}")
    return value


def load_calibration(path: str | Path) -> TwinParameters:
    """The parameters of a calibration file (one-line errors naming the file)."""
    from ruamel.yaml import YAML, YAMLError

    from ..files import read_bounded
    from ..protocol.source import MAX_BYTES

    path = Path(path)
    try:
        data = YAML(typ="safe").load(read_bounded(path, MAX_BYTES).decode("utf-8"))
    except OSError as exc:  # FileProblem among them: not a regular file, too large
        raise CalibrationError(f"calibration {path}: cannot read ({exc.strerror or exc})") \
            from None
    except UnicodeDecodeError as exc:
        raise CalibrationError(f"calibration {path}: not UTF-8 text (byte {exc.start})") \
            from None
    except YAMLError as exc:
        raise CalibrationError(f"calibration {path}: not YAML "
                               f"({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or not isinstance(data.get("parameters", {}), dict):
        raise CalibrationError(f"calibration {path}: expected 'parameters:' mapping")
    values = data.get("parameters") or {}
    known = {f.name for f in fields(TwinParameters)} - {"sensor_gains"}
    unknown = set(values) - known
    if unknown:
        raise CalibrationError(f"calibration {path}: unknown parameter "
                               f"{sorted(unknown)[0]!r} (known: {', '.join(PARAMETERS)})")
    gains = data.get("sensor_gains") or {}
    if not isinstance(gains, dict):
        raise CalibrationError(f"calibration {path}: sensor_gains must map sensors to gains")
    try:
        return TwinParameters(**{k: float(v) for k, v in values.items()},
                              sensor_gains={str(k): float(v) for k, v in gains.items()})
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"calibration {path}: {exc}") from None
