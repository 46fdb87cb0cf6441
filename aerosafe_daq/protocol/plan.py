"""A Plan: the protocol expanded into concrete trials and prompts, ready to run or dry-run.

Times in a trial are relative to its first cough (the compressor valve opening, ``t = 0``):
the fog of cough ``k`` runs ``fog_s`` before ``k * interval_s``; the baseline is the
``baseline_s`` just before the first fog; the record runs ``record_s`` from ``t = 0``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from ..catalog import PurifierModel
from .testbed import BASE_LAYOUT, Testbed

COUGHER_ROLES = ("cougher.rover", "cougher.fog", "cougher.compressor")
RELAY_ROLES = ("cougher.fog", "cougher.compressor")
PURIFIER_ROLES = ("purifier.rover", "purifier.fan")


@dataclass(frozen=True)
class AcState:
    power: bool
    fan: str | None = None
    location: str | None = None
    flow_m3_per_s: float = 0.0

    def label(self) -> str:
        if not self.power:
            return "off"
        where = f"@{self.location}" if self.location else ""
        return f"{self.fan}{where}"


@dataclass(frozen=True)
class PurifierState:
    power: bool
    cell: tuple[int, int] | None = None
    policy: bool = False
    """Placed live by the placement policy after the cough is heard."""
    fan: int | None = None
    cadr_m3_per_s: float = 0.0
    objective: str | None = None
    """What the live placement minimizes (``mrt``, ``exposure``); ``None``: the placer's own."""

    def label(self) -> str:
        if not self.power:
            return "off"
        where = "policy" if self.policy else f"{self.cell[0]},{self.cell[1]}"
        if self.objective is not None:
            where += f" ({self.objective})"
        return f"{where} f{self.fan}"


@dataclass(frozen=True)
class CoughSequence:
    count: int
    interval_s: float
    duration_s: float
    fog_s: float

    def onsets_s(self) -> list[float]:
        """Valve-opening time of each cough, from the first."""
        return [k * self.interval_s for k in range(self.count)]

    @property
    def span_s(self) -> float:
        """From the first valve opening to the last valve closing."""
        return (self.count - 1) * self.interval_s + self.duration_s


@dataclass(frozen=True)
class SettleRule:
    until: str  # "baseline" | "none"
    within_ug_m3: float = 0.0
    hold_s: float = 0.0
    timeout_s: float = 0.0

    def label(self) -> str:
        if self.until == "none":
            return "none"
        return f"±{self.within_ug_m3:g} ug/m3 {self.hold_s:g} s (max {self.timeout_s / 60:g} min)"


@dataclass(frozen=True)
class Trial:
    index: int
    """Position in the run, from 0."""
    entry: int
    """Which entry of the protocol's ``trials`` it came from."""
    repeat: int
    cough_cell: tuple[int, int]
    orientation: str
    ac: AcState
    purifier: PurifierState
    cough: CoughSequence
    baseline_s: float
    record_s: float
    settle: SettleRule
    layout: str = BASE_LAYOUT

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["cough_cell"] = list(self.cough_cell)
        out["purifier"]["cell"] = list(self.purifier.cell) if self.purifier.cell else None
        return out

    @property
    def roles(self) -> list[str]:
        """Device roles this trial drives."""
        roles = list(COUGHER_ROLES)
        if self.purifier.power:
            roles += PURIFIER_ROLES
        if self.ac.power:
            roles.append("ac")
        return roles


@dataclass(frozen=True)
class Prompt:
    text: str
    entry: int
    before_trial: int
    """Index of the trial the operator confirms before (== len(trials) at the end)."""


@dataclass(frozen=True)
class Skipped:
    entry: int
    reason: str


@dataclass
class Plan:
    """Everything a run needs: the trials in their realised order, prompts, and the context."""

    name: str
    seed: int
    steps: list[Trial | Prompt]
    testbed: Testbed
    purifier_model: PurifierModel | None
    rover_speed_m_per_s: dict[str, float]
    protocol_hash: str = ""
    skipped: list[Skipped] = field(default_factory=list)
    protocol: Any = None
    """The validated protocol model (``protocol.model.Protocol``)."""
    profile: Any = None
    """The validated device profile (``protocol.profile.DeviceProfile``)."""
    files: dict[str, str | None] = field(default_factory=dict)
    """The files it was loaded from, absolute: ``protocol_file``, ``devices_file`` (None when
    the protocol's own profile was used); what a resume reloads."""

    @property
    def trials(self) -> list[Trial]:
        return [s for s in self.steps if isinstance(s, Trial)]

    @property
    def prompts(self) -> list[Prompt]:
        return [s for s in self.steps if isinstance(s, Prompt)]


@dataclass(frozen=True)
class Action:
    """One device action of a trial. ``t_s`` is relative to the first cough; ``None`` means
    the setup before the baseline starts (moves and settings, each waited for)."""

    t_s: float | None
    role: str
    command: str
    detail: str = ""


def timeline(trial: Trial) -> list[Action]:
    """What the engine does in ``trial``, in order: the dry-run view of one trial."""
    cell = list(trial.cough_cell)
    out = [Action(None, "cougher.rover", "goto", f"cell {cell} heading {trial.orientation}")]
    purifier = trial.purifier
    if purifier.power and not purifier.policy:
        out.append(Action(None, "purifier.rover", "goto", f"cell {list(purifier.cell)}"))
    if purifier.power:
        out.append(Action(None, "purifier.fan", "set", f"on, fan {purifier.fan}"))
    else:
        out.append(Action(None, "purifier.fan", "set", "off"))
    out.append(Action(None, "ac", "set", trial.ac.label()))
    cough = trial.cough
    start = -cough.fog_s - trial.baseline_s
    out.append(Action(start, "recorder", "baseline", f"{trial.baseline_s:g} s"))
    for k, onset in enumerate(cough.onsets_s()):
        n = f"cough {k + 1}/{cough.count}"
        out.append(Action(onset - cough.fog_s, "cougher.fog", "on", n))
        out.append(Action(onset, "cougher.fog", "off", n))
        out.append(Action(onset, "cougher.compressor", "on", n))
        out.append(Action(onset + cough.duration_s, "cougher.compressor", "off", n))
        if k == 0 and purifier.policy:
            out.append(Action(onset, "purifier.rover", "goto", "cell chosen by the policy"))
    out.append(Action(trial.record_s, "recorder", "end of record", f"{trial.record_s:g} s"))
    if trial.settle.until != "none":
        out.append(Action(trial.record_s, "engine", "settle", trial.settle.label()))
    return sorted(out, key=lambda a: (a.t_s is not None, a.t_s or 0.0))


def relay_switches(trial: Trial) -> list[Action]:
    """The cough emulator's relay edges of ``trial``, in the order to make them: by time, and
    at equal times as the timeline has them (the fog closes before the valve opens)."""
    return [a for a in timeline(trial) if a.t_s is not None and a.role in RELAY_ROLES]
