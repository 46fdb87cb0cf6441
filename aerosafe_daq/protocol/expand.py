"""Expand a validated protocol into a Plan, checking every trial against testbed and profile.

Each field of a trial comes from, in this order: the trial or sweep entry, the protocol's
``defaults``, the built-in defaults below. Every value keeps the path it was written at, so a
problem is reported at the line that caused it. In a sweep, combinations that cannot be run
(the purifier on the cougher's cell; a cell under furniture of the combination's layout) are
left out and listed in ``Plan.skipped``; the same problem in an explicit ``trial:`` is an error.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any

from .. import units
from ..errors import Problem, printable
from .model import (
    AcSpec,
    CoughSpec,
    PromptEntry,
    Protocol,
    PurifierSpec,
    SettleBaseline,
    SweepEntry,
    TrialEntry,
    TrialSpec,
)
from .plan import AcState, CoughSequence, Prompt, PurifierState, SettleRule, Skipped, Trial
from .profile import DeviceProfile
from .source import Source
from .testbed import BASE_LAYOUT, Testbed

BUILTIN: dict[str, Any] = {
    "ac": AcSpec(power="off"),
    "purifier": PurifierSpec(power="off"),
    "baseline": 120.0,
    "record": 900.0,
    "settle": SettleBaseline(until="baseline"),
    "layout": BASE_LAYOUT,
}
BUILTIN_COUGH = {"count": 1, "interval": 60.0, "duration": 0.95, "fog": 3.0}

Loc = tuple[Any, ...]


class _Skip(Exception):
    """This sweep combination cannot run; the message says why."""


@dataclass
class Expander:
    protocol: Protocol
    source: Source
    testbed: Testbed
    profile: DeviceProfile

    def __post_init__(self) -> None:
        self.problems: list[Problem] = []
        self.skipped: list[Skipped] = []
        self.model = self.profile.purifier_model()

    # ---- entry points ---------------------------------------------------------------------
    def run(self, entries: list[tuple[int, Any]]) -> list[Trial | Prompt]:
        """Trials and prompts of the (index, entry) pairs, in run order."""
        steps: list[Trial | Prompt] = []
        count = 0
        for i, entry in entries:
            if isinstance(entry, PromptEntry):
                steps.append(Prompt(printable(entry.prompt), i, count))
                continue
            room = self.protocol.limits.trials - count
            if isinstance(entry, TrialEntry):
                specs = self._explicit(i, entry, room)
            else:
                specs = self._sweep(i, entry, room)
            for spec in specs:
                steps.append(Trial(index=count, **spec))
                count += 1
        return steps

    def _too_many(self, loc: Loc, what: str, count: int, room: int) -> bool:
        """Whether ``count`` trials are more than the ``room`` left under ``limits.trials``
        (a problem is recorded at ``loc`` when they are)."""
        if count <= room:
            return False
        limit = self.protocol.limits.trials
        self.problems.append(self.source.problem(loc, (
            f"{what} {count} trials, more than limits.trials ({limit}) allows"
            if room == limit else
            f"{what} {count} trials, more than the {max(room, 0)} left under limits.trials "
            f"({limit})") + "; raise limits.trials if the campaign is meant to be this large"))
        return True

    def _explicit(self, i: int, entry: TrialEntry, room: int) -> list[dict]:
        if self._too_many(("trials", i, "repeats"), "this entry repeats to", entry.repeats, room):
            return []
        values = _overlay(entry.trial, ("trials", i, "trial"))
        fields = self._resolve(values, ("trials", i, "trial"), in_sweep=False)
        if fields is None:
            return []
        return [dict(fields, entry=i, repeat=r) for r in range(entry.repeats)]

    def _sweep(self, i: int, entry: SweepEntry, room: int) -> list[dict]:
        sweep = entry.sweep
        base: Loc = ("trials", i, "sweep")
        names = sweep.factors
        combos: list[tuple[dict, tuple[int, ...]]] = []
        bound = 1  # the combinations before any is skipped: checked before walking them
        for name in names:
            values = getattr(sweep, name)
            cells = self.testbed.grid.rows * self.testbed.grid.cols
            bound *= sum(cells if _expands(name, v) else 1 for v in values)
        if self._too_many(base, "this sweep has", bound, self.protocol.limits.trials):
            return []
        runs_bound = min(bound, entry.sample or bound) * entry.repeats
        if self._too_many(base, "this sweep expands to", runs_bound, room):
            return []

        def walk(k: int, chosen: dict, levels: tuple[int, ...]) -> None:
            if k == len(names):
                combos.append((dict(chosen), levels))
                return
            name = names[k]
            for level, (value, loc) in enumerate(self._factor_values(sweep, name, base, chosen)):
                chosen[name] = (value, loc)
                walk(k + 1, chosen, levels + (level,))
            chosen.pop(name, None)

        walk(0, {}, ())
        resolved: list[tuple[dict, tuple[int, ...]]] = []
        for values, levels in combos:
            try:
                fields = self._resolve(values, base, in_sweep=True)
            except _Skip as why:
                self.skipped.append(Skipped(i, str(why)))
                continue
            if fields is not None:
                resolved.append((fields, levels))
        if entry.sample is not None:
            if entry.sample > len(resolved):
                self.problems.append(self.source.problem(
                    ("trials", i, "sample"), f"sample {entry.sample} is more than the sweep's "
                    f"{len(resolved)} runnable combinations"))
            else:
                drawn = random.Random(f"aerosafe/{self.protocol.seed}/{i}/sample")
                resolved = [resolved[k] for k in
                            sorted(drawn.sample(range(len(resolved)), entry.sample))]
        runs = [(dict(fields, entry=i, repeat=r), levels)
                for r in range(entry.repeats) for fields, levels in resolved]
        rng = random.Random(f"aerosafe/{self.protocol.seed}/{i}")
        if entry.order == "shuffled":
            rng.shuffle(runs)
        elif entry.order != "as-listed":
            factor = entry.order.blocked
            if factor not in names:
                self.problems.append(self.source.problem(
                    ("trials", i, "order"), f"cannot block on {factor!r}: it is not a factor of "
                    f"this sweep (factors: {', '.join(names) or 'none'})"))
            else:
                position = names.index(factor)
                groups: dict[int, list] = {}
                for run in runs:
                    groups.setdefault(run[1][position], []).append(run)
                runs = []
                for level in sorted(groups):
                    rng.shuffle(groups[level])
                    runs += groups[level]
        return [fields for fields, _ in runs]

    def _factor_values(self, sweep: Any, name: str, base: Loc, chosen: dict) -> list:
        values = getattr(sweep, name)
        layout = chosen.get("layout", (self._default("layout"), None))[0]
        out = []
        for k, value in enumerate(values):
            loc = base + (name, k)
            if name == "cough_cell" and value == "all":
                out += [(cell, loc) for cell in self.testbed.accessible_cells(layout)]
            elif name == "purifier" and value.cell == "all":
                cough = chosen.get("cough_cell", (None,))[0]
                out += [(value.model_copy(update={"cell": cell}), loc)
                        for cell in self.testbed.accessible_cells(layout) if cell != cough]
            else:
                out.append((value, loc))
        return out

    # ---- one trial ------------------------------------------------------------------------
    def _default(self, name: str) -> Any:
        value = getattr(self.protocol.defaults, name)
        return BUILTIN.get(name) if value is None else value

    def _get(self, values: dict, name: str) -> tuple[Any, Loc | None]:
        if name in values:
            return values[name]
        value = getattr(self.protocol.defaults, name)
        if value is not None:
            return value, ("defaults", name)
        return BUILTIN.get(name), None

    def _problem(self, loc: Loc | None, message: str, entry_loc: Loc) -> None:
        self.problems.append(self.source.problem(loc or entry_loc, message))

    def _resolve(self, values: dict, entry_loc: Loc, *, in_sweep: bool) -> dict | None:
        """The fields of one Trial, or None after recording problems (raises _Skip in sweeps)."""
        start = len(self.problems)
        testbed = self.testbed
        layout, layout_loc = self._get(values, "layout")
        if layout not in testbed.layout_names:
            self._problem(layout_loc, f"layout {layout!r} is not one of the testbed's layouts "
                          f"({', '.join(testbed.layout_names)})", entry_loc)
            layout = BASE_LAYOUT
        skippable = in_sweep and "layout" in values

        cell, cell_loc = self._get(values, "cough_cell")
        if cell is None:
            self._problem(None, "no cough_cell: give it in the trial, the sweep or defaults",
                          entry_loc)
        else:
            self._check_cell(cell, cell_loc, layout, "cough cell", entry_loc, skippable)
        orientation, _ = self._get(values, "orientation")
        if orientation is None:
            self._problem(None, "no orientation: give it in the trial, the sweep or defaults",
                          entry_loc)

        ac = self._ac(*self._get(values, "ac"), entry_loc)
        purifier = self._purifier(*self._get(values, "purifier"), entry_loc)
        if purifier.power and purifier.cell is not None:  # None: 'all' outside a sweep
            _, ploc = self._get(values, "purifier")
            ploc = ploc + ("cell",) if ploc else None
            self._check_cell(purifier.cell, ploc, layout, "purifier cell", entry_loc, skippable)
            if cell is not None and purifier.cell == tuple(cell):
                if in_sweep:
                    raise _Skip(f"purifier and cougher both at {list(cell)}")
                self._problem(ploc, f"purifier and cougher cannot share cell {list(cell)}",
                              entry_loc)
        cough, cough_loc = self._cough(values, entry_loc)
        baseline, _ = self._get(values, "baseline")
        record, record_loc = self._get(values, "record")
        if cough is not None and record < cough.span_s:
            self._problem(record_loc or cough_loc, f"record {record:g} s is shorter than the cough "
                          f"sequence ({cough.span_s:g} s)", entry_loc)
        settle_spec, settle_loc = self._get(values, "settle")
        settle = (SettleRule("none") if settle_spec.until == "none" else
                  SettleRule("baseline", settle_spec.within, settle_spec.hold, settle_spec.timeout))
        _, baseline_loc = self._get(values, "baseline")
        phases = [("baseline", baseline, baseline_loc), ("record", record, record_loc)]
        if settle_spec.until != "none":
            phases += [("settle timeout", settle.timeout_s, _sub(settle_loc, "timeout")),
                       ("settle hold", settle.hold_s, _sub(settle_loc, "hold"))]
        if cough is not None:
            phases.append(("cough sequence", cough.span_s, cough_loc))
        self._check_durations(phases, entry_loc)
        if len(self.problems) > start:
            return None
        return dict(cough_cell=tuple(cell), orientation=orientation, ac=ac, purifier=purifier,
                    cough=cough, baseline_s=baseline, record_s=record, settle=settle,
                    layout=layout)

    def _check_durations(self, phases: list[tuple[str, float, Loc | None]],
                         entry_loc: Loc) -> None:
        limit = self.protocol.limits.duration
        for what, seconds, loc in phases:
            if seconds > limit:
                self._problem(loc, f"{what} {_exactly(seconds)} is longer than "
                              f"limits.duration ({_exactly(limit)}); raise "
                              "limits.duration if it is meant to be", entry_loc)

    def _check_cell(self, cell: Any, loc: Loc | None, layout: str, what: str, entry_loc: Loc,
                    skippable: bool) -> None:
        reason = self.testbed.why_inaccessible(tuple(cell), layout)
        if reason is None:
            return
        if skippable and self.testbed.in_grid(tuple(cell)):
            raise _Skip(f"{what}: {reason}")
        self._problem(loc, f"{what}: {reason}", entry_loc)

    def _ac(self, spec: AcSpec, loc: Loc | None, entry_loc: Loc) -> AcState:
        unit = self.testbed.ac
        if unit is None:
            if spec.power == "on" or spec.location is not None:
                self._problem(loc, f"testbed {self.testbed.name!r} has no AC unit", entry_loc)
            return AcState(power=False)
        location = spec.location or unit.default_location
        if location not in unit.locations:
            self._problem(_sub(loc, "location"), f"AC location {location!r} is not one of "
                          f"{', '.join(unit.locations)}", entry_loc)
        if spec.power == "off":
            return AcState(power=False, location=location)
        fan = spec.fan or next(iter(unit.fans))
        if fan not in unit.fans:
            self._problem(_sub(loc, "fan"), f"AC fan level {fan!r} is not one the AC has "
                          f"({', '.join(unit.fans)})", entry_loc)
            return AcState(power=True, fan=fan, location=location)
        if self.profile.ac is None:
            self._problem(loc, "this trial turns the AC on but the device profile has no 'ac' "
                          "role", entry_loc)
        return AcState(True, fan, location, unit.fans[fan])

    def _purifier(self, spec: PurifierSpec, loc: Loc | None, entry_loc: Loc) -> PurifierState:
        if spec.power == "off":
            return PurifierState(power=False)
        missing = [r for r in ("purifier.rover", "purifier.fan") if self.profile.entry(r) is None]
        if missing:
            self._problem(loc, f"this trial uses the purifier but the device profile lacks "
                          f"{' and '.join(repr(m) for m in missing)}", entry_loc)
        if self.model is None:
            return PurifierState(True, _cell(spec.cell), spec.cell == "policy", spec.fan,
                                 objective=spec.objective)
        fan = spec.fan if spec.fan is not None else max(self.model.levels)
        if fan not in self.model.cadr_m3_per_s:
            self._problem(_sub(loc, "fan"), f"purifier fan level {fan} is not one the "
                          f"{self.model.name} has ({', '.join(map(str, self.model.levels))})",
                          entry_loc)
            return PurifierState(True, _cell(spec.cell), spec.cell == "policy", fan,
                                 objective=spec.objective)
        return PurifierState(True, _cell(spec.cell), spec.cell == "policy", fan,
                             self.model.cadr_m3_per_s[fan], objective=spec.objective)

    def _cough(self, values: dict, entry_loc: Loc) -> tuple[CoughSequence | None, Loc | None]:
        own, own_loc = values.get("cough", (None, None))
        defaults = self.protocol.defaults.cough or CoughSpec()
        merged, where = {}, {}
        for name, builtin in BUILTIN_COUGH.items():
            for spec, loc in ((own, own_loc), (defaults, ("defaults", "cough"))):
                if spec is not None and getattr(spec, name) is not None:
                    merged[name], where[name] = getattr(spec, name), _sub(loc, name)
                    break
            else:
                merged[name], where[name] = builtin, None
        if merged["count"] > self.protocol.limits.coughs:
            self._problem(where["count"] or own_loc, f"cough count {merged['count']} is more "
                          f"than limits.coughs ({self.protocol.limits.coughs})", entry_loc)
            return None, own_loc
        cough = CoughSequence(merged["count"], merged["interval"], merged["duration"],
                              merged["fog"])
        for name, role, value in (("fog", "fog", cough.fog_s),
                                  ("duration", "compressor", cough.duration_s)):
            relay = self.profile.entry(f"cougher.{role}")
            limit = getattr(relay, "max_on", None)
            if limit is not None and value > limit:
                self._problem(where[name] or own_loc, f"cough {name} {value:g} s is longer than "
                              f"the {role} relay may stay on (its max_on is {limit:g} s in the "
                              "device profile)", entry_loc)
        if cough.count > 1 and cough.interval_s < cough.fog_s + cough.duration_s:
            self._problem(where["interval"] or own_loc, f"cough interval {cough.interval_s:g} s "
                          f"is shorter than fog + duration ({cough.fog_s + cough.duration_s:g} s)",
                          entry_loc)
            return None, own_loc
        return cough, own_loc or ("defaults", "cough")


def _exactly(seconds: float) -> str:
    """A duration as written when it is whole minutes (``2 h 00 min``), else in seconds, so a
    value just past a limit does not print as the limit itself."""
    if seconds < 60 or seconds % 60 == 0:
        return units.format_duration(seconds)
    return f"{seconds:g} s"


def _expands(name: str, value: Any) -> bool:
    """Whether a sweep factor's value is ``all``: every accessible cell."""
    return (name == "cough_cell" and value == "all") or (
        name == "purifier" and getattr(value, "cell", None) == "all")


def _overlay(spec: TrialSpec, loc: Loc) -> dict[str, tuple[Any, Loc]]:
    return {name: (value, loc + (name,)) for name in type(spec).model_fields
            if (value := getattr(spec, name)) is not None}


def _sub(loc: Loc | None, name: str) -> Loc | None:
    return None if loc is None else loc + (name,)


def _cell(cell: Any) -> tuple[int, int] | None:
    return tuple(cell) if isinstance(cell, tuple) else None


def check_all_cell(protocol: Protocol, source: Source) -> list[Problem]:
    """``all`` for a cell belongs in a sweep only."""
    problems = []
    spots = [(protocol.defaults, ("defaults",))] + [
        (e.trial, ("trials", i, "trial")) for i, e in enumerate(protocol.trials)
        if isinstance(e, TrialEntry)]
    for spec, loc in spots:
        if spec.purifier is not None and spec.purifier.cell == "all":
            problems.append(source.problem(loc + ("purifier", "cell"),
                                           "cell: all belongs in a sweep; give one cell here"))
    return problems
