"""Read sessions back: ``Session(path)`` for one folder, ``Dataset(paths)`` for several.

Frames come from the Parquet tables (``pm``, ``events``, ``trials``) and ``session.json``
(``meta``); :meth:`Session.messages` decodes the MCAP itself by each channel's schema name,
this layout's and the older one alike (:func:`.schema.decode_message`: JSON topics to dicts,
events with their ``source``/``kind``/``value``/``trial``, audio to a dict with ``frames``).
Models read trials from a Dataset, never the MCAP.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import pandas as pd
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.records import Schema

from ..errors import AerosafeError
from ..files import MAX_JSON_BYTES, FileProblem, read_json_object
from .export import (
    EVENTS_NAME,
    EVENTS_TABLE,
    MCAP_NAME,
    PM_NAME,
    PM_TABLE,
    SESSION_NAME,
    TRIALS_NAME,
    TRIALS_TABLE,
)
from .schema import LEGACY_AUDIO_ENCODING, MESSAGE_ENCODING, decode_message


class SessionError(AerosafeError, OSError):
    """A session folder is missing a file or holds one that cannot be read."""


class JsonDecoderFactory(DecoderFactory):
    """mcap decoder for ``json`` channels (mcap ships none) and the old audio encoding, by
    the channel's schema name (:func:`.schema.decode_message`)."""

    def decoder_for(self, message_encoding: str,
                    schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding not in (MESSAGE_ENCODING, LEGACY_AUDIO_ENCODING):
            return None
        name = schema.name if schema is not None else None
        return lambda data: decode_message(name, message_encoding, data)


@dataclass(frozen=True)
class Message:
    """One decoded MCAP message. Times are UTC epoch ns: ``log_time`` the source's stamp on
    the session's epoch, ``publish_time`` the same or a remote node's own stamp (older
    recordings: the host monotonic stamp)."""

    topic: str
    log_time: int
    publish_time: int
    sequence: int
    data: Any


class Session:
    """One recorded session folder, read-only."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise SessionError(f"{self.path}: no such session folder")

    @property
    def id(self) -> str:
        return str(self.meta.get("session") or self.path.name)

    @cached_property
    def meta(self) -> dict[str, Any]:
        """session.json as a dict."""
        path = self.path / SESSION_NAME
        if not path.exists():
            raise SessionError(f"{path}: missing; run `aerosafe recover {self.path}`")
        try:
            return read_json_object(path, MAX_JSON_BYTES)
        except FileProblem as exc:
            raise SessionError(f"{path}: {exc}") from None

    @property
    def testbed_meta(self) -> dict[str, Any]:
        """The testbed session.json records (its sensors are what the tables name)."""
        testbed = self.meta.get("testbed")
        if not isinstance(testbed, dict) or not isinstance(testbed.get("sensors"), list):
            raise SessionError(f"{self.path / SESSION_NAME}: records no testbed with its "
                               "sensors, so the tables cannot be placed in the room")
        return testbed

    def _table(self, name: str) -> pd.DataFrame:
        path = self.path / name
        if not path.is_file():
            raise SessionError(f"{path}: missing; run `aerosafe recover {self.path}` to "
                               "rebuild the tables from recording.mcap")
        try:
            return pd.read_parquet(path)
        except Exception as exc:
            raise SessionError(f"{path}: unreadable Parquet ({type(exc).__name__}: {exc})") \
                from exc

    @cached_property
    def pm(self) -> pd.DataFrame:
        """One row per sample: session, trial, sensor, time (UTC), t (s from the first
        cough), pm (ug/m3), nc (#/cm3), typical_size (um)."""
        return self._table(PM_NAME)

    @cached_property
    def events(self) -> pd.DataFrame:
        """time, trial, source, kind, value (JSON text)."""
        return self._table(EVENTS_NAME)

    @cached_property
    def trials(self) -> pd.DataFrame:
        """One row per trial with its conditions, status and start/cough/end times."""
        return self._table(TRIALS_NAME)

    def messages(self, topic: str | Iterable[str] | None = None) -> Iterator[Message]:
        """Decoded messages of the finished MCAP in log-time order (all topics if ``None``)."""
        path = self.path / MCAP_NAME
        try:
            f = open(path, "rb")  # noqa: SIM115 - closed below, the generator may pause
        except FileNotFoundError as exc:
            raise SessionError(f"{path}: missing") from exc
        with f:
            reader = make_reader(f, decoder_factories=[JsonDecoderFactory()])
            try:
                if reader.get_summary() is None:
                    raise ValueError("no summary")
            except Exception as exc:
                raise SessionError(f"{path}: unfinished or torn recording; run "
                                   f"`aerosafe recover {self.path}` first") from exc
            topics = [topic] if isinstance(topic, str) else topic
            for _s, channel, msg, data in reader.iter_decoded_messages(topics=topics):
                yield Message(channel.topic, msg.log_time, msg.publish_time, msg.sequence, data)

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r})"


def _with_session(frame: pd.DataFrame, session: str) -> pd.DataFrame:
    if "session" in frame.columns:
        return frame
    return frame.assign(session=session)[["session", *frame.columns]]


def _empty(schema) -> pd.DataFrame:
    return schema.empty_table().to_pandas()


class Dataset:
    """Several sessions; frames concatenated, each row carrying its ``session`` id."""

    def __init__(self, paths: Iterable[str | Path | Session]):
        self.sessions = [p if isinstance(p, Session) else Session(p) for p in paths]
        ids = [s.id for s in self.sessions]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise SessionError(f"session ids appear twice in the dataset: {', '.join(dupes)}")

    def __len__(self) -> int:
        return len(self.sessions)

    def __iter__(self) -> Iterator[Session]:
        return iter(self.sessions)

    def _concat(self, attr: str, schema) -> pd.DataFrame:
        frames = [_with_session(getattr(s, attr), s.id) for s in self.sessions]
        if not frames:
            return _with_session(_empty(schema), "")
        return pd.concat(frames, ignore_index=True)

    @cached_property
    def pm(self) -> pd.DataFrame:
        return self._concat("pm", PM_TABLE)

    @cached_property
    def events(self) -> pd.DataFrame:
        return self._concat("events", EVENTS_TABLE)

    @cached_property
    def trials(self) -> pd.DataFrame:
        """Every trial of every session, keyed by (session, trial)."""
        return self._concat("trials", TRIALS_TABLE)

    @property
    def meta(self) -> dict[str, dict[str, Any]]:
        return {s.id: s.meta for s in self.sessions}
