"""The protocol file: what to run, as the experimenter writes it (DESIGN section 3).

These models only read the file; :mod:`.plan` resolves defaults and sweeps into trials, and
:mod:`.loader` checks everything against the testbed and the device profile.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BeforeValidator,
    Discriminator,
    Field,
    PositiveInt,
    PrivateAttr,
    Tag,
    model_validator,
)

from .fields import (
    Cell,
    CellFactor,
    Concentration,
    Duration,
    Model,
    Orientation,
    OrientationFactor,
    PositiveDuration,
    Power,
    PurifierCell,
    factor,
)

FACTORS = ("cough_cell", "orientation", "ac", "purifier", "cough", "baseline", "record",
           "settle", "layout")


class CoughSpec(Model):
    """One cough sequence: ``count`` coughs ``interval`` apart, each the fog machine for
    ``fog`` then the compressor valve for ``duration``. Unset fields come from the defaults."""

    count: PositiveInt | None = None
    interval: PositiveDuration | None = None
    duration: PositiveDuration | None = None
    fog: Duration | None = None


class SettleBaseline(Model):
    """Wait until every sensor is within ``within`` of its pre-trial baseline for ``hold``."""

    until: Literal["baseline"]
    within: Concentration = "3 ug/m3"
    hold: Duration = "30 s"
    timeout: PositiveDuration = "20 min"


class SettleNone(Model):
    until: Literal["none"]


Settle = Annotated[SettleBaseline | SettleNone, Field(discriminator="until")]


class AcSpec(Model):
    power: Power = "on"
    fan: str | None = None
    """A fan level of the testbed's AC unit; its first level when unset."""
    location: str | None = None
    """One of the testbed's AC locations, when the unit is moved between trials."""

    @model_validator(mode="after")
    def _fan_needs_power(self) -> AcSpec:
        if self.power == "off" and self.fan is not None:
            raise ValueError("AC fan level given but power is off")
        return self


class PurifierSpec(Model):
    power: Power = "on"
    cell: PurifierCell | None = None
    """``[row, col]``, ``policy`` (placed live by the placement policy), or in a sweep ``all``."""
    fan: PositiveInt | None = None
    """Fan level of the purifier; its top level when unset."""
    objective: Literal["mrt", "exposure"] | None = None
    """What the live placement of ``cell: policy`` minimizes: ``mrt`` (the paper's residence
    time, the default) or ``exposure`` (the time-integrated excess over the room, or over the
    testbed's ``occupied`` cells)."""

    @model_validator(mode="after")
    def _consistent(self) -> PurifierSpec:
        if self.power == "on" and self.cell is None:
            raise ValueError("a purifier that is on needs a cell: [row, col] or policy")
        if self.power == "off" and (self.cell is not None or self.fan is not None):
            raise ValueError("purifier cell or fan given but power is off")
        if self.objective is not None and self.cell != "policy":
            raise ValueError("objective is for the live placement: give it with cell: policy")
        return self


class TrialSpec(Model):
    """The conditions of one trial; every field unset here comes from ``defaults``."""

    cough_cell: Cell | None = None
    orientation: Orientation | None = None
    ac: AcSpec | None = None
    purifier: PurifierSpec | None = None
    cough: CoughSpec | None = None
    baseline: Duration | None = None
    """Recording before the first cough."""
    record: PositiveDuration | None = None
    """Recording after the first cough."""
    settle: Settle | None = None
    layout: str | None = None
    """Furniture layout of the testbed (``base`` or one of its ``layouts``)."""


class SweepSpec(Model):
    """Factors of a full factorial, each one value or a list; expanded in the order written."""

    cough_cell: CellFactor | None = None
    orientation: OrientationFactor | None = None
    ac: factor(AcSpec) | None = None
    purifier: factor(PurifierSpec) | None = None
    cough: factor(CoughSpec) | None = None
    baseline: factor(Duration) | None = None
    record: factor(PositiveDuration) | None = None
    settle: factor(Settle) | None = None
    layout: factor(str) | None = None
    _written: list[str] = PrivateAttr(default_factory=list)

    @model_validator(mode="wrap")
    @classmethod
    def _keep_written_order(cls, data: Any, handler: Any) -> SweepSpec:
        model = handler(data)
        if isinstance(data, dict):
            model._written = [k for k in data if k in cls.model_fields and data[k] is not None]
        return model

    @property
    def factors(self) -> list[str]:
        """Factor names in the order the user wrote them."""
        return list(self._written)


class Blocked(Model):
    blocked: Literal[FACTORS]  # type: ignore[valid-type]


def _read_order(value: Any) -> Any:
    # `order: blocked: ac` is not valid YAML, so accept "blocked: ac" as a string as well.
    if isinstance(value, str) and value.startswith("blocked"):
        _, _, name = value.partition(":")
        return {"blocked": name.strip()}
    if not isinstance(value, dict) and value not in ("as-listed", "shuffled"):
        raise ValueError(f"order is as-listed, shuffled or {{blocked: FACTOR}}, got "
                         f"{value!r:.40}")
    return value


Order = Annotated[Literal["as-listed", "shuffled"] | Blocked, BeforeValidator(_read_order)]


class SweepEntry(Model):
    sweep: SweepSpec
    sample: PositiveInt | None = None
    """Run only this many of the sweep's runnable combinations, drawn with the protocol seed
    (a fractional design, for factorials too large to run whole); before ``repeats``."""
    repeats: PositiveInt = 1
    order: Order = "as-listed"
    """``as-listed``, ``shuffled`` (with the protocol seed) or ``{blocked: factor}``: grouped by
    that factor's values in the order written, shuffled within each group."""


class TrialEntry(Model):
    trial: TrialSpec
    repeats: PositiveInt = 1


class PromptEntry(Model):
    prompt: Annotated[str, Field(min_length=1)]
    """Shown to the operator, who confirms before the run goes on (e.g. to move furniture)."""


def _entry_kind(value: Any) -> str | None:
    """The union tag of a ``trials`` entry. Tags are not keys of the entry (``sweep entry``,
    not ``sweep``): pydantic puts the tag in an error's location, and a tag spelt like a key
    would be taken for it, so an error in ``order:`` would be placed at ``sweep:``."""
    for kind, model in (("sweep", SweepEntry), ("trial", TrialEntry), ("prompt", PromptEntry)):
        if isinstance(value, model):  # serializing a validated entry
            return f"{kind} entry"
    if isinstance(value, dict):
        kinds = [k for k in ("sweep", "trial", "prompt") if k in value]
        return f"{kinds[0]} entry" if len(kinds) == 1 else None
    return None


Entry = Annotated[
    Annotated[SweepEntry, Tag("sweep entry")] | Annotated[TrialEntry, Tag("trial entry")]
    | Annotated[PromptEntry, Tag("prompt entry")],
    Discriminator(
        _entry_kind,
        custom_error_type="entry_kind",
        custom_error_message="each entry of trials has exactly one of sweep:, trial: or prompt:",
    ),
]


class Limits(Model):
    """How large a protocol may grow before it is refused as a likely mistake (``repeats:
    1000000``, ``record: 1e300 s``). A campaign meant to be that large raises them here."""

    trials: PositiveInt = 10_000
    """The most trials the whole protocol may expand to."""
    duration: PositiveDuration = "24 h"
    """The longest any one phase of a trial may be: baseline, record, the settle's timeout
    and hold, a cough sequence."""
    coughs: PositiveInt = 1000
    """The most coughs one trial's sequence may have."""


class Protocol(Model):
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$", max_length=80)]
    """Also names the session folder, so letters, digits, '.', '_' and '-' only."""
    description: str = ""
    testbed: str
    """Path of the testbed file, relative to this file."""
    devices: str
    """Path of the device profile, relative to this file."""
    seed: int = 0
    aerosol: str | None = None
    """What the simulated cough releases in this protocol's runs (``fog``, ``salt``,
    ``respiratory``); the testbed's ``aerosol`` when unset. Real devices ignore it."""
    defaults: TrialSpec = TrialSpec()
    trials: Annotated[list[Entry], Field(min_length=1)]
    limits: Limits = Limits()
