"""Recording: the live MCAP writer, Parquet export, salvage of torn recordings, readers.

- :class:`Recorder` writes a session folder while a run goes (``recording.mcap`` flushed
  every 0.5 s on a writer thread; ``pm/events/trials.parquet`` at each trial's end;
  ``session.json``).
- :func:`recover` turns a torn ``recording.mcap`` (killed process) into a finished one and
  rebuilds the tables, replacing none with a worse one (what it replaces goes to
  ``previous/``).
- :class:`Session` and :class:`Dataset` read sessions back as pandas frames.
"""

from .export import (
    SESSION_KEYS,
    scrub_secrets,
)
from .reader import Dataset, JsonDecoderFactory, Message, Session, SessionError
from .salvage import RecoverySummary, SalvageError, recover
from .schema import LEGACY_AUDIO_ENCODING, decode_audio, decode_message, encode_audio
from .writer import Recorder, RecordingError

__all__ = ["LEGACY_AUDIO_ENCODING", "SESSION_KEYS", "Dataset", "JsonDecoderFactory",
           "Message", "Recorder", "RecordingError", "RecoverySummary", "SalvageError",
           "Session", "SessionError", "decode_audio", "decode_message", "encode_audio",
           "recover", "scrub_secrets"]
