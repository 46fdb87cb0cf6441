"""Recover a session whose process died: a torn ``recording.mcap`` becomes a finished one.

A killed recorder leaves the MCAP without its summary, so ``make_reader`` cannot open it. It
is read linearly (``NonSeekingReader``) up to the tear: every complete chunk comes back, the
partial one at the tear cannot (the writer flushes every ``flush_interval_s``, so that is at
most the last flush interval). Those messages are re-written, as they were (their schemas,
old or new, and times), into a new, indexed MCAP with session.json as its ``session``
metadata record; the original is kept as ``recording.mcap.torn``, and the Parquet tables are
rebuilt from it. Messages are read by their channel's schema name (:mod:`.schema`), so a
recording in the older layout recovers as well. Chunks are checked against their CRC, so a
damaged chunk ends the reading as a tear does instead of giving back garbage.

Recover never loses data: the rebuilt tables and audio replace the folder's only when they are
no worse, and what they replace is kept under ``previous/`` (:mod:`.install`). A recording
that gives back nothing at all (a header-only, damaged or foreign file) raises
:class:`SalvageError` and leaves the folder as it was.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ..datatypes import PM_FIELDS
from ..errors import AerosafeError
from ..files import MAX_JSON_BYTES, read_json_object
from .audio import AUDIO_DIR, AudioExportError, export_audio, trial_of
from .export import (
    EVENTS_NAME,
    MCAP_NAME,
    PM_NAME,
    SESSION_NAME,
    TRIALS_NAME,
    build_tables,
    iso_utc,
    write_json_atomic,
)
from .install import Placed, Previous, install_audio, install_table
from .schema import (
    METADATA_NAME,
    PROFILE,
    MessageDecodeError,
    decode_message,
    session_metadata,
)
from .tables import PARTS_DIR

MAGIC = b"\x89MCAP0\r\n"


class SalvageError(AerosafeError, ValueError):
    """A recording cannot be recovered at all (missing, empty, not MCAP)."""


@dataclass
class RecoverySummary:
    """What :func:`recover` brought back."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)
    """Messages recovered per topic."""
    last_log_time_ns: int | None = None
    torn_path: Path | None = None
    """Where the torn original was kept; ``None`` when the file was already finished."""
    tear: str | None = None
    """Why reading stopped early, when it did."""
    bytes_read: int = 0
    skipped: int = 0
    """Complete messages that could not be decoded into table rows (kept in the MCAP)."""
    audio_files: list[Path] = field(default_factory=list)
    """The ``audio/trial-NNNN.flac`` files rebuilt from the recording (and put in place)."""
    audio_problem: str | None = None
    meta_problem: str | None = None
    """Why ``session.json`` was left without the recovery's note, when it was."""
    placed: list[Placed] = field(default_factory=list)
    """What became of each rebuilt table and audio file (:mod:`.install`)."""
    previous: Path | None = None
    """The ``previous/<UTC time>/`` folder holding what was replaced; None when nothing was."""

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def _finished(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:
        return False


def _linear(path: Path, summary: RecoverySummary) -> Iterator[tuple]:
    """Every complete (schema, channel, message) up to the tear, in file order."""
    with open(path, "rb") as f:
        try:
            yield from NonSeekingReader(f, validate_crcs=True).iter_messages(
                log_time_order=False)
        except Exception as exc:  # EndOfFile, McapError, a CRC, lz4/struct errors at the tear
            text = " ".join(str(exc).split())
            summary.tear = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
        summary.bytes_read = f.tell()


def _free_name(path: Path, suffix: str) -> Path:
    """``path`` with ``suffix`` (``x.torn``), or the first ``x.torn.N`` not yet taken: what an
    earlier recover set aside is never overwritten."""
    free = path.with_name(path.name + suffix)
    n = 1
    while free.exists() or free.is_symlink():
        free = path.with_name(f"{path.name}{suffix}.{n}")
        n += 1
    return free


class Rows:
    """The pm and events table rows of MCAP messages, as the recorder keeps them."""

    def __init__(self) -> None:
        self.pm: list[tuple] = []
        self.events: list[tuple] = []
        self.skipped = 0

    def add(self, topic: str, log_ns: int, data: bytes, schema_name: str | None = None,
            message_encoding: str = "json") -> None:
        """Keep the row of one message, decoded by its channel's schema name and encoding."""
        try:
            if topic.startswith("/pm/"):
                body = decode_message(schema_name, message_encoding, data)
                values = tuple(float(body[k]) for k in PM_FIELDS)
                self.pm.append((topic[len("/pm/"):], body.get("trial"), log_ns, values))
            elif topic == "/events":
                body = decode_message(schema_name, message_encoding, data)
                self.events.append((log_ns, body.get("trial"), body["source"], body["kind"],
                                    body.get("value")))
        except (MessageDecodeError, ValueError, KeyError, TypeError, AttributeError):
            self.skipped += 1


def recover(session_dir: str | Path) -> RecoverySummary:
    """Rebuild a finished ``recording.mcap`` and the Parquet tables of a session folder.

    A torn recording is kept as ``recording.mcap.torn``; an already finished one is left
    alone and only the tables are rebuilt. A rebuilt table or audio file replaces the
    folder's only when it is no worse, and what it replaces is kept under
    ``previous/<UTC time>/`` (:mod:`.install`; ``placed`` says what became of each). Raises
    :class:`SalvageError`, touching nothing, when there is nothing to recover (no file,
    0 bytes, not MCAP, or not one message that can be read).
    """
    folder = Path(session_dir)
    path = folder / MCAP_NAME
    if not path.is_file():
        raise SalvageError(f"{path}: no recording here; is this a session folder?")
    size = path.stat().st_size
    if size == 0:
        raise SalvageError(f"{path}: empty file (0 bytes): the process ended before its first "
                           "flush; nothing to recover")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise SalvageError(f"{path}: not an MCAP file (starts with {head[:8]!r}); "
                           "nothing to recover")
    summary = RecoverySummary(path=path)
    rows = Rows()
    tmp = None
    try:
        if _finished(path):
            for schema, channel, msg in _linear(path, summary):
                _count(summary, channel.topic, msg.log_time)
                rows.add(channel.topic, msg.log_time, msg.data, _name(schema),
                         channel.message_encoding)
        else:
            tmp = _rewrite(path, summary, rows)
        if summary.total <= rows.skipped:  # no message, or none that decodes
            what = (f"{summary.total} message(s), none readable" if summary.total
                    else "no message")
            raise SalvageError(f"{path}: nothing could be salvaged from its {size} bytes "
                               f"({what}; {summary.tear or 'the recording holds none'}); the "
                               "recording and the tables are left as they were")
        if tmp is not None:
            summary.torn_path = _free_name(path, ".torn")
            os.replace(path, summary.torn_path)
            os.replace(tmp, path)
    finally:
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    summary.skipped = rows.skipped
    previous = Previous(folder)
    if any(topic.startswith("/audio/") for topic in summary.messages):
        _rebuild_audio(folder, path, rows.events, summary, previous)
    session = _session_id(folder)
    pm, events, trials = build_tables(session, rows.pm, rows.events, open_status="torn")
    for name, table in ((PM_NAME, pm), (EVENTS_NAME, events), (TRIALS_NAME, trials)):
        summary.placed.append(install_table(folder, name, table, previous))
    summary.previous = previous.dir
    _note_recovery(folder, session, summary)
    shutil.rmtree(folder / PARTS_DIR, ignore_errors=True)  # the run's cache of the tables
    return summary


def last_stamp_ns(session_dir: str | Path) -> int | None:
    """The latest stamp (UTC epoch ns) a session holds: its recording's last message (or the
    set-aside one of a resume that died copying it) and session.json's ``end_ns``; None when
    it holds none. A resumed run on the simulated clock starts after it."""
    folder = Path(session_dir)
    stamps = [last_log_time_ns(folder / name) for name in (MCAP_NAME, PREVIOUS_NAME)]
    meta = _session_json(folder) or {}
    stamps.append(meta.get("end_ns") if isinstance(meta.get("end_ns"), int) else None)
    found = [s for s in stamps if s]
    return max(found) if found else None


def last_log_time_ns(path: Path) -> int | None:
    """The latest message log time of a recording, finished (from its summary) or torn (from
    its chunk headers up to the tear, without decompressing them); None when it has none."""
    if not path.is_file():
        return None
    try:
        with open(path, "rb") as f:
            stats = make_reader(f).get_summary().statistics
        if stats is not None and stats.message_count:
            return int(stats.message_end_time)
    except Exception:  # torn (no summary), or not an MCAP at all
        pass
    last = None
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=True).records:
                if isinstance(record, Chunk) and record.uncompressed_size:
                    stamp = record.message_end_time
                elif isinstance(record, Message):
                    stamp = record.log_time
                else:
                    continue
                last = stamp if last is None else max(last, stamp)
        except Exception:  # the tear, or not an MCAP
            pass
    return last


PREVIOUS_NAME = ".recording.mcap.prev"
"""Where a resumed session's earlier recording waits while it is copied into the new one."""


def previous_recording(session_dir: str | Path) -> Path | None:
    """Set a session's recording aside for a resumed run to copy: ``.recording.mcap.prev``.

    A torn recording is recovered first. If a set-aside recording is already there, an
    earlier resume died while copying it: it is still whole, and the partial copy in
    ``recording.mcap`` is dropped. ``None`` when the session has no recording yet, or only
    one that gives back nothing while the folder has no table either (killed before its
    first flush: it is kept as ``recording.mcap.torn``). With tables, such a recording raises
    :class:`SalvageError`: recording anew would rewrite the tables without what they hold.
    """
    folder = Path(session_dir)
    path, prev = folder / MCAP_NAME, folder / PREVIOUS_NAME
    if prev.exists():
        path.unlink(missing_ok=True)
        return prev
    if not path.exists() or path.stat().st_size == 0:
        path.unlink(missing_ok=True)
        return None
    if not _finished(path):
        try:
            recover(folder)
        except SalvageError:
            if any((folder / name).exists() for name in (PM_NAME, EVENTS_NAME, TRIALS_NAME)):
                raise  # the tables hold what the recording lost: a new one must not replace them
            torn = _free_name(path, ".torn")  # nothing recorded anywhere yet: keep it, record anew
            os.replace(path, torn)
            return None
    os.replace(path, prev)
    return prev


def messages_of(path: Path) -> Iterator[tuple[str | None, str, str, int, int, bytes]]:
    """``(schema name, message encoding, topic, log_time, publish_time, data)`` of every
    message of a finished MCAP, in file order."""
    summary = RecoverySummary(path=path)
    for schema, channel, msg in _linear(path, summary):
        yield (_name(schema), channel.message_encoding, channel.topic, msg.log_time,
               msg.publish_time, msg.data)
    if summary.tear:
        raise SalvageError(f"{path}: unreadable past byte {summary.bytes_read} "
                           f"({summary.tear})")


def _rebuild_audio(folder: Path, path: Path, events: list[tuple], summary: RecoverySummary,
                   previous: Previous) -> None:
    """The per-trial FLAC files again, from the (now finished) recording's audio: built in
    ``.recover-audio/``, then each put in ``audio/`` unless the file there is longer."""
    starts: dict[int, int] = {}
    spans: list[tuple[int, int, int | None]] = []
    for log, trial, source, kind, _value in sorted(events, key=lambda r: r[0]):
        if source == "engine" and trial is not None and kind == "trial_start":
            starts[trial] = log
        elif source == "engine" and kind == "trial_end" and trial in starts:
            spans.append((trial, starts.pop(trial), log))
    spans += [(trial, start, None) for trial, start in starts.items()]
    spans.sort(key=lambda span: span[1])
    with open(path, "rb") as f:
        reader = make_reader(f)
        topics = [t for t in summary.messages if t.startswith("/audio/")]
        messages = ((channel.topic, trial_of(msg.log_time, spans), msg.data)
                    for _, channel, msg in reader.iter_messages(topics=topics))
        staging = folder / ".recover-audio"
        shutil.rmtree(staging, ignore_errors=True)
        try:
            try:
                staged = export_audio(staging, messages)
            except AudioExportError as exc:
                staged = list(exc.paths)
                summary.audio_problem = str(exc).replace(str(staging), str(folder))
            placed = install_audio(folder, staged, AUDIO_DIR, previous)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    summary.placed += placed
    summary.audio_files = [folder / p.name for p in placed if p.outcome != "kept"]


def _count(summary: RecoverySummary, topic: str, log_ns: int) -> None:
    summary.messages[topic] = summary.messages.get(topic, 0) + 1
    if summary.last_log_time_ns is None or log_ns > summary.last_log_time_ns:
        summary.last_log_time_ns = log_ns


def _rewrite(path: Path, summary: RecoverySummary, rows: Rows) -> Path:
    """Write what a torn ``path`` holds up to its tear as a finished MCAP beside it,
    ``.recording.mcap.tmp``, and return that; the caller decides whether it replaces ``path``."""
    tmp = path.with_name(f".{path.name}.tmp")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    seen: set[tuple[str, int, int]] = set()
    try:
        with open(tmp, "wb") as out:
            writer = Writer(out, compression=CompressionType.LZ4)
            writer.start(profile=_profile(path), library="aerosafe_daq recover")
            for schema, channel, msg in _linear(path, summary):
                key = (channel.topic, msg.sequence, msg.log_time)
                if key in seen:  # a record read twice must not become two samples
                    continue
                seen.add(key)
                if channel.id not in channels:
                    sid = 0
                    if schema is not None:
                        if schema.id not in schemas:
                            schemas[schema.id] = writer.register_schema(
                                schema.name, schema.encoding, schema.data)
                        sid = schemas[schema.id]
                    channels[channel.id] = writer.register_channel(
                        channel.topic, channel.message_encoding, sid, dict(channel.metadata))
                writer.add_message(channels[channel.id], log_time=msg.log_time,
                                   publish_time=msg.publish_time, sequence=msg.sequence,
                                   data=msg.data)
                _count(summary, channel.topic, msg.log_time)
                rows.add(channel.topic, msg.log_time, msg.data, _name(schema),
                         channel.message_encoding)
            meta = _session_json(path.parent)
            if meta is not None:
                writer.add_metadata(METADATA_NAME, session_metadata(meta))
            writer.finish()
            out.flush()
            os.fsync(out.fileno())
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp


def _name(schema: Any) -> str | None:
    return schema.name if schema is not None else None


def _profile(path: Path) -> str:
    """The torn file's header profile (an older recording's is ``""``), else ours."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_header().profile
    except Exception:
        return PROFILE


def _session_json(folder: Path) -> dict[str, Any] | None:
    try:
        return read_json_object(folder / SESSION_NAME, MAX_JSON_BYTES)
    except OSError:  # FileProblem among them
        return None


def _session_id(folder: Path) -> str:
    meta = _session_json(folder)
    return str(meta["session"]) if meta and "session" in meta else folder.name


def _note_recovery(folder: Path, session: str, summary: RecoverySummary) -> None:
    meta_path = folder / SESSION_NAME
    meta = _session_json(folder)
    if meta is None:
        if meta_path.exists() or meta_path.is_symlink():  # not ours to throw away: kept
            try:
                os.replace(meta_path, _free_name(meta_path, ".unreadable"))
            except OSError:  # left as it is, without the note, rather than overwritten
                summary.meta_problem = f"{meta_path} is unreadable and could not be moved aside"
                return
        meta = {"schema_version": 1, "session": session}
    meta["recovered"] = {
        "messages": summary.total, "per_topic": summary.messages, "tear": summary.tear,
        "torn_file": summary.torn_path.name if summary.torn_path else None,
        "last_log_time": (iso_utc(summary.last_log_time_ns)
                          if summary.last_log_time_ns is not None else None),
        "files": {p.name: p.outcome for p in summary.placed},
        "previous": (summary.previous.relative_to(folder).as_posix()
                     if summary.previous is not None else None)}
    if meta.get("end") is None and summary.last_log_time_ns is not None:
        meta["end"] = iso_utc(summary.last_log_time_ns)
    write_json_atomic(meta, meta_path)
