"""The message layouts of ``recording.mcap``, and the decoders of the layouts older ones used.

Every channel is ``json`` with a ``jsonschema`` schema, named so Foxglove knows what it is:

- ``/pm/<sensor>``: ``aerosafe.PmSample``, one flat object of numbers per reading (plot
  ``/pm/pm-00.pm2_5`` in Foxglove's Plot panel).
- ``/events``: Foxglove's ``foxglove.Log`` (``timestamp``, ``level``, ``message``, ``name`` =
  the event's source, ``file``, ``line``) plus the event itself, which Foxglove ignores and our
  tables read: ``source``, ``kind``, ``value`` (any JSON), ``trial``, ``host_ns``.
- ``/audio/<mic>``: Foxglove's ``foxglove.RawAudio`` (``data`` base64 of interleaved int16 LE,
  ``format`` ``pcm-s16``, ``sample_rate``, ``number_of_channels``) plus ``first_frame``,
  ``overflow`` and ``adc_ns`` (the block's first frame on the host monotonic clock).
- ``/pose/<agent>``: Foxglove's ``foxglove.PoseInFrame`` plus the cell and heading.

``timestamp`` fields are UTC epoch ``{sec, nsec}``. Recordings made before this layout used a
``aerosafe.Event`` schema on ``/events`` and the :data:`LEGACY_AUDIO_ENCODING` message encoding
on ``/audio/<mic>``; :func:`decode_message` reads both, by schema name and encoding.
"""

from __future__ import annotations

import base64
import json
import math
from typing import Any

import numpy as np

from ..datatypes import PM_FIELDS, AudioBlock, Pose
from ..errors import AerosafeError

PROFILE = "aerosafe"
"""The MCAP header's profile: not ``ros1``/``ros2``, whose rules the file does not follow."""
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
LEGACY_AUDIO_ENCODING = "x-aerosafe-pcm"
"""Old audio message encoding: u32 LE header length, JSON header, interleaved int16 LE PCM."""
LEGACY_EVENT_SCHEMA = "aerosafe.Event"
AUDIO_FORMAT = "pcm-s16"
METADATA_NAME = "session"
"""The MCAP metadata record holding session.json (its ``json`` value)."""
EPOCH_FLOOR_NS = 10**18
"""Stamps below this (before September 2001) are not on the epoch: an old recording's
``publish_time`` was the host monotonic clock."""

LOG_LEVELS = {"UNKNOWN": 0, "DEBUG": 1, "INFO": 2, "WARNING": 3, "ERROR": 4, "FATAL": 5}
"""foxglove.LogLevel."""


class MessageDecodeError(AerosafeError, ValueError):
    """A recorded message does not have the layout its channel says."""


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
         "required": ["sec", "nsec"]}
PM_SCHEMA = {"type": "object", "title": "aerosafe.PmSample",
             "description": "One SPS30 reading: mass ug/m3 (pm*), number #/cm3 (nc*), typical "
                            "size um. host_ns is on the session's monotonic clock; a reading of "
                            "a remote sensor (aerosafe node) also has the node's own stamp "
                            "(node_ns) and the node-minus-session clock offset between them.",
             "properties": {**{k: _NUM for k in PM_FIELDS}, "host_ns": _INT, "status": _INT,
                            "trial": {"type": ["integer", "null"]},
                            "node_ns": _INT, "clock_offset_ns": _INT, "node": _STR},
             "required": [*PM_FIELDS, "host_ns", "status"]}
EVENT_SCHEMA = {
    "type": "object", "title": "foxglove.Log",
    "description": "A log message (Foxglove's Log), one per event: name is the event's source. "
                   "source, kind, value (any JSON), trial and host_ns (session monotonic "
                   "clock) are the event itself, for aerosafe's tables.",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of log message"},
        "level": {"title": "foxglove.LogLevel", "description": "Log level",
                  "oneOf": [{"title": k, "const": v} for k, v in LOG_LEVELS.items()]},
        "message": {"type": "string", "description": "Log message"},
        "name": {"type": "string", "description": "Process or node name"},
        "file": {"type": "string", "description": "Filename"},
        "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        "source": _STR, "kind": _STR, "value": {}, "trial": {"type": ["integer", "null"]},
        "host_ns": _INT},
    "required": ["timestamp", "level", "message", "name", "file", "line", "source", "kind",
                 "value", "trial", "host_ns"]}
_XYZ = {"type": "object", "properties": {k: _NUM for k in "xyz"}}
POSE_SCHEMA = {
    "type": "object", "title": "foxglove.PoseInFrame",
    "description": "A rover's pose: Foxglove's PoseInFrame (frame 'testbed': x east, y north, "
                   "metres from the south-west corner; yaw from the heading), plus its grid "
                   "cell and heading.",
    "properties": {"timestamp": _TIME,
                   "frame_id": {"type": "string"},
                   "pose": {"type": "object", "properties": {
                       "position": _XYZ,
                       "orientation": {"type": "object",
                                       "properties": {k: _NUM for k in "xyzw"}}}},
                   "cell": {"type": "array", "items": _INT},
                   "heading": {"type": "string"}, "moving": {"type": "boolean"},
                   "x_m": {"type": ["number", "null"]},
                   "y_m": {"type": ["number", "null"]}, "host_ns": _INT},
    "required": ["timestamp", "frame_id", "pose", "cell", "heading", "host_ns"]}
AUDIO_SCHEMA = {
    "type": "object", "title": "foxglove.RawAudio",
    "description": "A single block of an audio bitstream (Foxglove's RawAudio), plus the "
                   "block's first_frame index since the stream started (gaps show as jumps), "
                   "overflow (the driver lost frames before it) and adc_ns (its first frame "
                   "on the host monotonic clock).",
    "properties": {
        "timestamp": {**_TIME, "description": "Timestamp of the start of the audio block"},
        "data": {"type": "string", "contentEncoding": "base64",
                 "description": "Audio data. The samples in the data must be interleaved and "
                                "little-endian"},
        "format": {"type": "string",
                   "description": "Audio format. Only 'pcm-s16' is currently supported"},
        "sample_rate": {"type": "integer", "minimum": 0, "description": "Sample rate in Hz"},
        "number_of_channels": {"type": "integer", "minimum": 0,
                               "description": "Number of channels in the audio block"},
        "first_frame": _INT, "overflow": {"type": "boolean"}, "adc_ns": _INT},
    "required": ["timestamp", "data", "format", "sample_rate", "number_of_channels",
                 "first_frame", "overflow", "adc_ns"]}
SCHEMAS = {"pm": PM_SCHEMA, "events": EVENT_SCHEMA, "pose": POSE_SCHEMA, "audio": AUDIO_SCHEMA}
YAW_RAD = {"E": 0.0, "N": math.pi / 2, "W": math.pi, "S": -math.pi / 2}
WARN_KINDS = frozenset({"interlock", "paused", "aborted", "skipped", "interrupted",
                        "settle timeout", "dropped", "back"})
"""Event kinds logged at WARNING (``error`` is ERROR, a trial that did not end done WARNING)."""


def stamp(epoch_ns: int) -> dict[str, int]:
    """Foxglove's ``{sec, nsec}`` of an epoch-ns stamp."""
    epoch_ns = int(epoch_ns)
    return {"sec": epoch_ns // 1_000_000_000, "nsec": epoch_ns % 1_000_000_000}


def stamp_ns(value: dict[str, Any]) -> int:
    """Epoch ns of a ``{sec, nsec}`` stamp."""
    return int(value["sec"]) * 1_000_000_000 + int(value["nsec"])


def pose_message(pose: Pose, log_ns: int, host_ns: int) -> dict[str, Any]:
    """The ``/pose/<agent>`` message of ``pose``, stamped ``log_ns`` (session epoch)."""
    half = YAW_RAD.get(pose.heading[:1].upper(), 0.0) / 2  # "N" or "north"
    return {"timestamp": stamp(log_ns),
            "frame_id": "testbed",
            "pose": {"position": {"x": pose.x_m or 0.0, "y": pose.y_m or 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half),
                                     "w": math.cos(half)}},
            "cell": list(pose.cell), "heading": pose.heading, "moving": pose.moving,
            "x_m": pose.x_m, "y_m": pose.y_m, "host_ns": int(host_ns)}


# -- events -------------------------------------------------------------------------------

def parse_value(value: Any) -> Any:
    """An event's ``value`` as recorded: ``events.parquet`` keeps JSON text, the MCAP a value."""
    if isinstance(value, str):
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


def event_level(kind: str, value: Any) -> int:
    """The foxglove.LogLevel of an event: ERROR for device errors, WARNING for interlocks,
    pauses, drops and trials that did not end done, INFO otherwise."""
    value = parse_value(value)
    status = value.get("status") if kind == "trial_end" and isinstance(value, dict) else None
    if kind == "error":
        return LOG_LEVELS["ERROR"]
    if kind in WARN_KINDS or (status is not None and status != "done"):
        return LOG_LEVELS["WARNING"]
    return LOG_LEVELS["INFO"]


def trial_summary(trial: dict[str, Any]) -> str:
    """One line of a trial's conditions (its ``trial_start`` value)."""
    ac = trial.get("ac") or {}
    purifier = trial.get("purifier") or {}
    ac_text = f"{ac.get('fan')}@{ac.get('location')}" if ac.get("power") else "off"
    purifier_text = (f"{list(purifier.get('cell') or [])} fan {purifier.get('fan')}"
                     if purifier.get("power") else "off")
    return (f"cough at {list(trial.get('cough_cell') or [])} {trial.get('orientation')}, "
            f"AC {ac_text}, purifier {purifier_text}, layout {trial.get('layout', 'base')}")


def event_text(source: str, kind: str, value: Any, trial: Any) -> str:
    """One readable line of an event: ``trial 3 | cougher.fog on``, ``ac ack: low@north``."""
    value = parse_value(value)
    if kind == "trial_start" and isinstance(value, dict):
        detail = trial_summary(value)
    elif kind == "trial_end" and isinstance(value, dict):
        note = (value.get("conditions") or {}).get("note")
        detail = str(value.get("status", "")) + (f" ({note})" if note else "")
    elif kind == "cough" and isinstance(value, dict):
        detail = f"valve open, cough {value.get('number', 1)}"
    elif isinstance(value, dict):
        detail = str(value["detail"]) if "detail" in value else json.dumps(value, default=str)
    else:
        detail = "" if value is None else str(value)
    prefix = "" if trial is None or (isinstance(trial, float) and math.isnan(trial)) \
        else f"trial {int(trial)} | "
    return f"{prefix}{source} {kind}" + (f": {detail}" if detail else "")


def event_message(source: str, kind: str, value: Any, trial: int | None, host_ns: int,
                  log_ns: int) -> dict[str, Any]:
    """The ``/events`` message (a foxglove.Log) of one event, stamped ``log_ns`` (epoch)."""
    return {"timestamp": stamp(log_ns), "level": event_level(kind, value),
            "message": event_text(source, kind, value, trial), "name": str(source),
            "file": "", "line": 0, "source": str(source), "kind": str(kind), "value": value,
            "trial": None if trial is None else int(trial), "host_ns": int(host_ns)}


def _event(body: Any) -> dict[str, Any]:
    """An ``/events`` body with both the event's fields and the Log's, whatever wrote it."""
    if not isinstance(body, dict):
        raise MessageDecodeError(f"event message is {type(body).__name__}, not an object")
    if "kind" not in body:  # a foxglove.Log that another tool wrote: the line is the event
        body = {**body, "source": body.get("name", ""), "kind": "log",
                "value": body.get("message"), "trial": None}
    body.setdefault("trial", None)
    body.setdefault("level", event_level(body["kind"], body.get("value")))
    body.setdefault("name", body.get("source", ""))
    body.setdefault("message", event_text(body.get("source", ""), body["kind"],
                                          body.get("value"), body["trial"]))
    return body


# -- audio --------------------------------------------------------------------------------

def _frames_2d(frames: Any) -> np.ndarray:
    frames = np.asarray(frames)
    return frames[:, None] if frames.ndim == 1 else frames


def encode_audio(block: AudioBlock, samplerate: int, *, epoch_ns: int | None = None) -> bytes:
    """One ``/audio/<mic>`` message (a foxglove.RawAudio) of ``block``.

    ``epoch_ns`` is the block's first frame on the epoch, its ``timestamp`` (the recorder
    gives it; default ``adc_ns`` as it is).
    """
    frames = _frames_2d(block.frames)
    pcm = np.ascontiguousarray(frames, dtype="<i2").tobytes()
    when = block.adc_ns if epoch_ns is None else epoch_ns
    return json.dumps({"timestamp": stamp(when), "data": base64.b64encode(pcm).decode("ascii"),
                       "format": AUDIO_FORMAT, "sample_rate": int(samplerate),
                       "number_of_channels": int(frames.shape[1]),
                       "first_frame": int(block.first_frame),
                       "overflow": bool(block.overflow), "adc_ns": int(block.adc_ns)},
                      separators=(",", ":")).encode()


def _pcm(raw: bytes, channels: int) -> np.ndarray:
    if channels <= 0 or len(raw) % (2 * channels):
        raise MessageDecodeError(f"audio block of {len(raw)} bytes is not whole int16 frames "
                                 f"of {channels} channel(s)")
    return np.frombuffer(raw, dtype="<i2").reshape(-1, channels).astype(np.int16)


def _raw_audio(body: dict[str, Any]) -> dict[str, Any]:
    if body.get("format") != AUDIO_FORMAT:
        raise MessageDecodeError(f"audio format {body.get('format')!r} is not {AUDIO_FORMAT!r}")
    out = {k: v for k, v in body.items() if k != "data"}
    out["frames"] = _pcm(base64.b64decode(body["data"], validate=True),
                         int(body["number_of_channels"]))
    out["samplerate"], out["channels"] = int(body["sample_rate"]), int(body["number_of_channels"])
    return out


def _legacy_audio(data: bytes) -> dict[str, Any]:
    size = int.from_bytes(data[:4], "little")
    header = json.loads(data[4:4 + size])
    header["frames"] = _pcm(data[4 + size:], int(header["channels"]))
    header["sample_rate"], header["number_of_channels"] = header["samplerate"], header["channels"]
    return header


def _is_legacy_audio(data: bytes) -> bool:
    """An old ``x-aerosafe-pcm`` message: a RawAudio one starts ``{"``; an old one with its
    u32 LE header length, which would have to be 8827 bytes to look the same."""
    return data[:2] != b'{"'


def decode_audio(data: bytes, message_encoding: str | None = None) -> dict[str, Any]:
    """An audio message's fields plus ``frames``, int16 ``(frames, channels)``, and the
    ``samplerate`` and ``channels`` of either layout (RawAudio JSON, or the old
    ``x-aerosafe-pcm`` one: told apart by ``message_encoding``, else by the bytes)."""
    try:
        legacy = (message_encoding == LEGACY_AUDIO_ENCODING if message_encoding is not None
                  else _is_legacy_audio(data))
        return _legacy_audio(data) if legacy else _raw_audio(json.loads(data))
    except MessageDecodeError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise MessageDecodeError(f"audio message does not decode: "
                                 f"{type(exc).__name__}: {exc}") from exc


# -- any message --------------------------------------------------------------------------

def decode_message(schema_name: str | None, message_encoding: str, data: bytes) -> Any:
    """A recorded message as our code reads it, by its channel's schema name and encoding.

    Audio (``foxglove.RawAudio``, or the old encoding) is :func:`decode_audio`'s dict;
    events (``foxglove.Log``, or the old ``aerosafe.Event``) a dict with ``source``,
    ``kind``, ``value``, ``trial``, ``host_ns`` and the Log's fields; other JSON as it is.
    ``None`` for an encoding that is not ours.
    """
    if message_encoding == LEGACY_AUDIO_ENCODING:
        return decode_audio(data, message_encoding)
    if message_encoding != MESSAGE_ENCODING:
        return None
    try:
        body = json.loads(data)
    except ValueError as exc:
        raise MessageDecodeError(f"not JSON: {exc}") from exc
    if schema_name == AUDIO_SCHEMA["title"]:
        try:
            return _raw_audio(body)
        except MessageDecodeError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise MessageDecodeError(f"audio message does not decode: "
                                     f"{type(exc).__name__}: {exc}") from exc
    if schema_name in (EVENT_SCHEMA["title"], LEGACY_EVENT_SCHEMA):
        return _event(body)
    return body


def upgrade(schema_name: str | None, message_encoding: str, data: bytes,
            log_ns: int) -> bytes:
    """A message of an older recording in this layout (events and audio change; the rest
    is as it was)."""
    if message_encoding == LEGACY_AUDIO_ENCODING:
        old = decode_audio(data, message_encoding)
        block = AudioBlock(old["frames"], int(old["adc_ns"]), int(old["first_frame"]),
                           overflow=bool(old.get("overflow")))
        return encode_audio(block, int(old["samplerate"]), epoch_ns=log_ns)
    if schema_name == LEGACY_EVENT_SCHEMA:
        body = decode_message(schema_name, message_encoding, data)
        return to_json(event_message(body["source"], body["kind"], body.get("value"),
                                     body.get("trial"), int(body.get("host_ns") or 0), log_ns))
    return data


def to_json(obj: Any) -> bytes:
    """Compact, strict JSON bytes of a message (non-JSON values as their text).

    NaN and infinities are written as ``null``: they are not JSON, and Foxglove (any strict
    parser) refuses a message holding them. Our readers take ``null`` back as NaN."""
    try:
        return json.dumps(obj, separators=(",", ":"), default=str, allow_nan=False).encode()
    except ValueError:  # a non-finite number somewhere (a sensor's NaN)
        return json.dumps(_finite(obj), separators=(",", ":"), default=str,
                          allow_nan=False).encode()


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def session_metadata(meta: dict[str, Any]) -> dict[str, str]:
    """The ``session`` metadata record of session.json: all of it as JSON in ``json``, and
    a few of its keys as text for tools that list metadata."""
    out = {"json": json.dumps(meta, default=str, allow_nan=False)}
    for key in ("schema_version", "session", "start", "end", "protocol_hash", "seed",
                "operator"):
        value = meta.get(key)
        if value is not None:
            out[key] = str(value)
    return out
