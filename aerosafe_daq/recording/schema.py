"""The message layouts of ``recording.mcap``: JSON schemas of each topic and the audio layout.

``/pm/<sensor>``, ``/pose/<agent>`` and ``/events`` are JSON with a JSON schema.
``/audio/<mic>`` uses :data:`AUDIO_ENCODING`: ``uint32 LE header length | JSON header |
interleaved int16 LE PCM`` (Foxglove's RawAudio is protobuf only, and protobuf is not a
dependency).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from ..datatypes import PM_FIELDS, AudioBlock, Pose

AUDIO_ENCODING = "x-aerosafe-pcm"
"""Message encoding of ``/audio/<mic>``: u32 LE header length, JSON header, int16 LE PCM."""

_NUM = {"type": "number"}
_INT = {"type": "integer"}
PM_SCHEMA = {"type": "object", "title": "aerosafe.PmSample",
             "properties": {**{k: _NUM for k in PM_FIELDS}, "host_ns": _INT, "status": _INT,
                            "trial": {"type": ["integer", "null"]},
                            "node_ns": _INT, "clock_offset_ns": _INT, "node": {"type": "string"}},
             "description": "host_ns is on the session clock; a reading of a remote sensor "
                            "(aerosafe node) also has the node's own stamp (node_ns) and the "
                            "node-minus-session clock offset used between them.",
             "required": [*PM_FIELDS, "host_ns", "status"]}
EVENT_SCHEMA = {"type": "object", "title": "aerosafe.Event",
                "properties": {"source": {"type": "string"}, "kind": {"type": "string"},
                               "value": {}, "trial": {"type": ["integer", "null"]},
                               "host_ns": _INT},
                "required": ["source", "kind", "value"]}
_XYZ = {"type": "object", "properties": {k: _NUM for k in "xyz"}}
POSE_SCHEMA = {
    "type": "object", "title": "foxglove.PoseInFrame",
    "description": "A rover's pose: Foxglove's PoseInFrame (frame 'testbed': x east, y north, "
                   "metres from the south-west corner; yaw from the heading), plus its grid "
                   "cell and heading.",
    "properties": {"timestamp": {"type": "object", "properties": {"sec": _INT, "nsec": _INT}},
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
YAW_RAD = {"E": 0.0, "N": math.pi / 2, "W": math.pi, "S": -math.pi / 2}


def pose_message(pose: Pose, log_ns: int, host_ns: int) -> dict[str, Any]:
    """The ``/pose/<agent>`` message of ``pose``, stamped ``log_ns`` (session epoch)."""
    half = YAW_RAD.get(pose.heading[:1].upper(), 0.0) / 2  # "N" or "north"
    return {"timestamp": {"sec": log_ns // 1_000_000_000, "nsec": log_ns % 1_000_000_000},
            "frame_id": "testbed",
            "pose": {"position": {"x": pose.x_m or 0.0, "y": pose.y_m or 0.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half),
                                     "w": math.cos(half)}},
            "cell": list(pose.cell), "heading": pose.heading, "moving": pose.moving,
            "x_m": pose.x_m, "y_m": pose.y_m, "host_ns": int(host_ns)}


AUDIO_SCHEMA = {"type": "object", "title": "aerosafe.AudioBlockHeader",
                "description": "Header of an x-aerosafe-pcm message; PCM follows it.",
                "properties": {"adc_ns": _INT, "first_frame": _INT, "overflow": {},
                               "samplerate": _INT, "channels": _INT,
                               "format": {"const": "pcm-s16le"}},
                "required": ["adc_ns", "first_frame", "samplerate", "channels", "format"]}
SCHEMAS = {"pm": PM_SCHEMA, "events": EVENT_SCHEMA, "pose": POSE_SCHEMA, "audio": AUDIO_SCHEMA}


def encode_audio(block: AudioBlock, samplerate: int) -> bytes:
    """One audio message: header length, JSON header, interleaved int16 little-endian PCM."""
    frames = np.asarray(block.frames)
    if frames.ndim == 1:
        frames = frames[:, None]
    header = json.dumps({"adc_ns": int(block.adc_ns), "first_frame": int(block.first_frame),
                         "overflow": bool(block.overflow), "samplerate": int(samplerate),
                         "channels": int(frames.shape[1]), "format": "pcm-s16le"}).encode()
    pcm = np.ascontiguousarray(frames, dtype="<i2").tobytes()
    return len(header).to_bytes(4, "little") + header + pcm


def decode_audio(data: bytes) -> dict[str, Any]:
    """The header fields of an audio message plus ``frames``, int16 ``(frames, channels)``."""
    size = int.from_bytes(data[:4], "little")
    header = json.loads(data[4:4 + size])
    pcm = np.frombuffer(data, dtype="<i2", offset=4 + size)
    header["frames"] = pcm.reshape(-1, header["channels"]).astype(np.int16)
    return header
