"""Load protocol, testbed and device-profile files; every problem becomes ``file:line:col``.

``load_protocol(path)`` is the one call the CLI and the engine make: it reads the protocol,
the testbed and profile it names (paths relative to the protocol), validates all three,
checks them against each other, expands the trials and returns a :class:`Plan` -- or raises
one :class:`ProtocolError` listing every problem found in any of the files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, TypeAdapter, ValidationError

from .. import examples
from ..errors import Problem, ProtocolError, snippet
from .expand import Expander, check_all_cell
from .model import Entry, Protocol
from .plan import COUGHER_ROLES, Plan
from .profile import DeviceProfile, check_profile
from .source import Source, read_yaml
from .testbed import Testbed, check_testbed

_ENTRY = TypeAdapter(Entry)
_PLACEHOLDER_TRIALS = [{"prompt": "placeholder"}]


def load_testbed(path: str | Path, name: str | None = None) -> Testbed:
    """Read and check a testbed file, or a shipped testbed by name (``chamber-3x3``)."""
    path = examples.resolve("testbed", path)
    source = _mapping(read_yaml(path, name), "a testbed", Testbed)
    testbed, problems = validate(Testbed, source)
    if testbed is not None:
        problems += check_testbed(testbed, source)
        testbed, more = _resolve_sim_files(testbed, Path(path).parent, source)
        problems += more
    _raise(problems)
    return testbed


def _resolve_sim_files(testbed: Testbed, folder: Path, source: Source
                       ) -> tuple[Testbed, list[Problem]]:
    """The testbed's aerosol and calibration files made absolute and checked."""
    from ..sim.aerosol import AerosolError, load_aerosol, shipped_aerosols
    from ..sim.twin import CalibrationError, load_calibration

    problems: list[Problem] = []
    update: dict[str, str] = {}
    if testbed.aerosol.endswith((".yaml", ".yml")) and testbed.aerosol not in shipped_aerosols():
        update["aerosol"] = str((folder / testbed.aerosol).resolve())  # a name stays as written
    if testbed.calibration is not None:
        update["calibration"] = str((folder / testbed.calibration).resolve())
    resolved = testbed.model_copy(update=update)
    try:
        load_aerosol(resolved.aerosol)
    except AerosolError as exc:
        problems.append(source.problem(("aerosol",), str(exc)))
    if resolved.calibration is not None:
        try:
            load_calibration(resolved.calibration)
        except CalibrationError as exc:
            problems.append(source.problem(("calibration",), str(exc)))
    return resolved, problems


def load_profile(path: str | Path, testbed: Testbed | None = None,
                 name: str | None = None) -> DeviceProfile:
    """Read and check a device profile, or a shipped one by name (``sim``, ``lab``)."""
    path = examples.resolve("devices", path)
    source = _mapping(read_yaml(path, name), "a device profile", DeviceProfile)
    profile, problems = validate(DeviceProfile, source)
    if profile is not None:
        problems += check_profile(profile, source, testbed)
        for entry in _entries(profile):
            if getattr(entry, "calibration", None):  # relative to the profile, as all paths
                entry.calibration = str((Path(path).parent / entry.calibration).resolve())
            for secret in ("key_file", "token_file"):  # ~ is the home folder; never read here
                if getattr(entry, secret, None):
                    setattr(entry, secret, str(
                        (Path(path).parent / Path(getattr(entry, secret)).expanduser()).resolve()))
    _raise(problems)
    return profile


def _entries(model: BaseModel):
    """Every model nested in ``model`` (a profile's device entries among them)."""
    for name in type(model).model_fields:
        value = getattr(model, name)
        values = value.values() if isinstance(value, dict) else (
            value if isinstance(value, list) else [value])
        for item in values:
            if isinstance(item, BaseModel):
                yield item
                yield from _entries(item)


def load_protocol(path: str | Path, devices: str | Path | None = None) -> Plan:
    """Read, check and expand a protocol file (or a shipped protocol by name) into a Plan.

    ``devices`` is a device profile to use instead of the one the protocol names (``aerosafe
    run --devices``); a relative path is taken from the current directory.
    """
    path = examples.resolve("protocol", path)
    source = _mapping(read_yaml(path, str(path)), "a protocol", Protocol)
    if devices is not None:
        source.data["devices"] = str(examples.resolve("devices", devices).resolve())
    protocol, problems = validate(Protocol, source)
    entries: list[tuple[int, Any]] | None = None
    if protocol is None:  # still check what can be checked, so all problems come at once
        protocol, entries = _partial(source)
    else:
        entries = list(enumerate(protocol.trials))
    testbed = _load_ref(source, "testbed", path, problems, load_testbed)
    profile = _load_ref(source, "devices", path, problems,
                        lambda target, name: load_profile(target, testbed, name))
    if protocol is None or testbed is None or profile is None:
        _raise(problems)
        raise AssertionError("unreachable: a file failed to load without a problem")
    problems += _check_roles(profile, testbed, source)
    if protocol.aerosol is not None:
        from ..sim.aerosol import AerosolError, load_aerosol

        name = protocol.aerosol
        if name.endswith((".yaml", ".yml")):
            name = str((path.parent / name).resolve())
        try:
            load_aerosol(name)
            testbed = testbed.model_copy(update={"aerosol": name})
        except AerosolError as exc:
            problems.append(source.problem(("aerosol",), str(exc)))
    problems += check_all_cell(protocol, source)
    expander = Expander(protocol, source, testbed, profile)
    steps = expander.run(entries)
    problems += expander.problems
    _raise(problems)
    speeds = {agent: getattr(profile.entry(f"{agent}.rover"), "speed", 0.0)
              for agent in ("cougher", "purifier")}
    plan = Plan(name=protocol.name, seed=protocol.seed, steps=steps, testbed=testbed,
                purifier_model=profile.purifier_model(), rover_speed_m_per_s=speeds,
                skipped=expander.skipped, protocol=protocol, profile=profile)
    plan.protocol_hash = _hash(protocol, testbed, profile, plan)
    plan.files = {"protocol_file": str(path.resolve()),
                  "devices_file": source.data["devices"] if devices is not None else None}
    return plan


def validate(model: type[BaseModel], source: Source) -> tuple[Any, list[Problem]]:
    """Validate ``source.data`` as ``model``; problems at the lines where they were written."""
    notes: dict = {}
    try:
        return model.model_validate(source.data, context={"suggestions": notes}), []
    except ValidationError as exc:
        return None, [_problem(source, error, notes) for error in exc.errors()]


_NEEDED_TO_CHECK = ("name", "testbed", "devices")
"""Header keys without which the trials cannot be checked; any other that fails validation is
dropped for the check (its problem is already reported)."""


def _partial(source: Source) -> tuple[Protocol | None, list[tuple[int, Any]]]:
    """The protocol's header and each trial entry that validates on its own.

    Used when the whole file does not validate, so that the trials can still be checked
    against the testbed and every problem is reported in one go. Header fields that failed
    are left out (their problems are already reported); the built-in defaults stand in.
    """
    data = dict(source.data)
    data["trials"] = _PLACEHOLDER_TRIALS
    header = None
    for _ in range(3):
        try:
            header = Protocol.model_validate(data)
            break
        except ValidationError as exc:
            for error in exc.errors():
                loc = error["loc"]
                if loc and loc[0] == "defaults" and len(loc) > 1 and isinstance(
                        data.get("defaults"), dict):
                    data["defaults"] = {k: v for k, v in data["defaults"].items() if k != loc[1]}
                elif loc and loc[0] not in _NEEDED_TO_CHECK:  # left to its built-in default
                    data.pop(loc[0], None)
                else:
                    return None, []  # name, testbed or devices: nothing to check against
    if header is None:
        return None, []
    entries = []
    raw = source.data.get("trials")
    for i, item in enumerate(raw if isinstance(raw, list) else []):
        try:
            entries.append((i, _ENTRY.validate_python(item)))
        except ValidationError:
            continue
    return header, entries


def _load_ref(source: Source, key: str, protocol_path: Path, problems: list[Problem],
              load: Any) -> Any:
    ref = source.get((key,))
    if not isinstance(ref, str):
        return None  # reported by validation
    target = Path(ref) if Path(ref).is_absolute() else protocol_path.parent / ref
    if not target.exists():  # a shipped one by name (``testbed: chamber-3x3``)
        target = examples.shipped(key, ref) or target
    if not target.is_file():
        problems.append(source.problem((key,), f"{key} file {ref!r} not found "
                                       f"(looked for {target})"))
        return None
    try:
        return load(target, str(target))
    except ProtocolError as exc:
        problems += exc.problems
        return None


def _check_roles(profile: DeviceProfile, testbed: Testbed, source: Source) -> list[Problem]:
    name = source.get(("devices",))
    problems = [source.problem(("devices",), f"device profile {name!r} has no driver for sensor "
                               f"{s.id!r} of testbed {testbed.name!r}")
                for s in testbed.sensors if profile.entry(f"sensors.{s.id}") is None]
    missing = [r for r in COUGHER_ROLES if profile.entry(r) is None]
    if missing:
        problems.append(source.problem(("devices",), f"device profile {name!r} lacks "
                                       f"{', '.join(repr(m) for m in missing)}, which every "
                                       "trial needs"))
    return problems


_MESSAGES = {
    "dict_type": "expected a mapping (key: value)",
    "model_type": "expected a mapping (key: value)",
    "model_attributes_type": "expected a mapping (key: value)",
    "list_type": "expected a list",
    "string_type": "expected text",
    "int_type": "expected a whole number",
    "int_from_float": "expected a whole number",
    "int_parsing": "expected a whole number",
    "bool_type": "expected true or false",
    "bool_parsing": "expected true or false",
    "float_type": "expected a number",
    "float_parsing": "expected a number",
}


_BOUNDS = {
    "greater_than": "must be more than {gt}",
    "greater_than_equal": "must be {ge} or more",
    "less_than_equal": "must be {le} or less",
    "too_short": "needs at least {min_length} item(s)",
    "too_long": "may have at most {max_length} items",
    "string_too_short": "must not be empty",
    "string_too_long": "may be at most {max_length} characters",
}
_PATTERNS = {  # what each pattern a model uses asks for, in words
    r"^[A-Za-z0-9][A-Za-z0-9._-]*$": "letters, digits, '.', '_' and '-', starting with a "
                                     "letter or digit",
    r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$": "up to 64 letters, digits, '.', '_' and '-', "
                                          "starting with a letter or digit",
    r"^https?://": "a URL starting http:// or https://",
    r"^mqtts?://": "a URL starting mqtt:// or mqtts://",
}


def _problem(source: Source, error: dict, notes: dict) -> Problem:
    loc = tuple(error["loc"])
    path = source.data_path(loc)
    kind = error["type"]
    if kind == "extra_forbidden":
        key = loc[-1]
        close, allowed = notes.get((id(source.get(path[:-1])), key), (None, []))
        hint = (f" (did you mean {close!r}?)" if close else
                f" (allowed here: {', '.join(allowed)})" if allowed else "")
        return source.problem(path, f"unknown key {snippet(key)}{hint}", key=True)
    if kind == "missing":
        return source.problem(path, f"missing required key {loc[-1]!r}")
    if kind in ("value_error", "assertion_error"):
        message = error["msg"].split(", ", 1)[1] if ", " in error["msg"] else error["msg"]
        return source.problem(path, message)
    where = _dotted(path)
    ctx = error.get("ctx") or {}
    tag = str(ctx.get("discriminator", "tag")).strip("'")
    if kind == "union_tag_invalid":
        message = f"{tag} {ctx.get('tag')!r} is not one of {ctx.get('expected_tags')}"
    elif kind == "union_tag_not_found":
        message = f"missing {tag!r}"
    elif kind == "literal_error":
        message = f"{snippet(error['input'])} is not {ctx.get('expected')}"
    elif kind in _MESSAGES:
        message = f"{_MESSAGES[kind]}, got {snippet(error.get('input'))}"
    elif kind in _BOUNDS:
        message = f"{_BOUNDS[kind].format(**ctx)}, got {snippet(error.get('input'))}"
    elif kind == "string_pattern_mismatch":
        wanted = _PATTERNS.get(str(ctx.get("pattern")), f"text matching {ctx.get('pattern')}")
        message = f"expected {wanted}, got {snippet(error.get('input'))}"
    else:
        message = error["msg"]
    return source.problem(path, f"{where}: {message}" if where else message)


def _dotted(path: tuple) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _mapping(source: Source, what: str, model: type[BaseModel]) -> Source:
    """``source`` when it is a mapping with at least one of ``model``'s keys.

    A file that is something else entirely (a password file, a log, a CSV) is refused in one
    line that quotes none of it: listing its lines as unknown keys would print the file.
    """
    if not isinstance(source.data, dict):
        kind = type(source.data).__name__
        raise ProtocolError([Problem(source.name, *source.where(()),
                                     f"expected {what}: a mapping of keys, found a {kind}")])
    if source.data and not any(_has_key(model.model_fields, key) for key in source.data):
        raise ProtocolError([Problem(
            source.name, *source.where(()),
            f"expected {what}: none of its {len(source.data)} keys is one "
            f"({', '.join(model.model_fields)})")])
    return source


def _has_key(fields: dict, key: Any) -> bool:
    return isinstance(key, str) and key in fields


def _raise(problems: list[Problem]) -> None:
    if problems:
        raise ProtocolError(problems)


_HASHED_WHEN_SET = ("limits",)


def _hash(protocol: Protocol, testbed: Testbed, profile: DeviceProfile, plan: Plan) -> str:
    resolved = {
        # fields added since the first release are hashed only when set, so that a session
        # recorded before they existed still resumes
        "protocol": protocol.model_dump(mode="json", exclude={
            name for name in _HASHED_WHEN_SET
            if getattr(protocol, name) == type(protocol).model_fields[name].default}),
        "testbed": testbed.model_dump(mode="json"),
        "devices": profile.model_dump(mode="json"),
        "order": [t.to_dict() for t in plan.trials],
    }
    text = json.dumps(resolved, sort_keys=True, separators=(",", ":"))
    return "sha256:" + hashlib.sha256(text.encode()).hexdigest()
