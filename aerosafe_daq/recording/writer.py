"""Record a session live: one MCAP on a writer thread, Parquet tables at each trial's end.

Producers (sensor loops, the audio callback, the engine) call :meth:`Recorder.pm`,
:meth:`~Recorder.audio`, :meth:`~Recorder.event` and :meth:`~Recorder.pose`. These never
block: they put onto a bounded queue and, when it is full, drop the item and count it (the
writer thread records each run of drops as a ``recorder``/``dropped`` event). The writer thread
owns the ``mcap.Writer``, flushes it every ``flush_interval_s`` of wall time (so a SIGKILL loses
at most that, plus what was still queued) and keeps the rows the Parquet tables are built from.

Topics and message layouts (Foxglove's well-known schemas where one fits) are in
:mod:`.schema`. The whole file is lz4-compressed: mcap compresses per file, and zstd gains
nothing on PCM. Both times are UTC epoch ns, mapped from the host ``monotonic_ns`` by one
wall/monotonic anchor taken at start: ``log_time`` is the source's stamp (the host stamp of
a reading, event or pose, the converter time of an audio block), ``publish_time`` the same
or, for a remote reading, the node's own stamp less its clock offset; the monotonic stamps
stay in the messages (``host_ns``, ``adc_ns``). At :meth:`~Recorder.finish` session.json goes
into the MCAP as its ``session`` metadata record. At each trial's end the writer thread hands
the trial's rows to :class:`~.tables.SessionTables` and its audio file to
:class:`~.audio.TrialAudio`. ``resume=True`` continues a session: its earlier recording is
copied into the new ``recording.mcap`` first (an older layout's events and audio rewritten in
this one), so a session always has one.

:meth:`Recorder.subscribe` hands every message to a callback as it is written (a live viewer),
decoded as :meth:`Session.messages <.reader.Session.messages>` would return it.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
from mcap.writer import CompressionType, Writer

from ..clock import Clock, RealClock
from ..datatypes import PM_FIELDS, AudioBlock, PmSample, Pose
from ..errors import AerosafeError
from ..files import MAX_JSON_BYTES, read_json_object
from .audio import TrialAudio
from .export import (
    EVENTS_NAME,
    MCAP_NAME,
    PM_NAME,
    SESSION_NAME,
    TRIALS_NAME,
    finished_trial_rows,
    iso_utc,
    session_meta,
    trial_records,
    write_json_atomic,
)
from .reader import Message
from .salvage import Rows, messages_of, previous_recording
from .schema import (
    EPOCH_FLOOR_NS,
    MESSAGE_ENCODING,
    METADATA_NAME,
    PROFILE,
    SCHEMA_ENCODING,
    SCHEMAS,
    decode_audio,
    encode_audio,
    event_message,
    pose_message,
    session_metadata,
    to_json,
    upgrade,
)
from .tables import SessionTables

log = logging.getLogger(__name__)

_STOP = object()


class RecordingError(AerosafeError, RuntimeError):
    """The recorder cannot do what was asked (folder in use, writer stuck or stopped)."""


def epoch_anchor_ns(clock: Clock) -> int:
    """Offset that maps ``clock.monotonic_ns()`` to UTC epoch ns, from one wall/mono anchor."""
    m0 = clock.monotonic_ns()
    wall = clock.time_ns()
    m1 = clock.monotonic_ns()
    return wall - (m0 + m1) // 2


class _Snapshot:
    def __init__(self) -> None:
        self.done = threading.Event()
        self.ended: list = []
        self.open: list = []
        self.events: list = []


class Recorder:
    """Writes one session folder: ``recording.mcap`` live, tables and ``session.json``.

    ``meta`` is what the caller knows (protocol, protocol_hash, testbed, device_profile,
    sensors, operator, seed); secrets are removed before it is written. ``attempt_of(trial)``
    is the attempt number the run's ledger gave the trial's latest start (None: count them
    here). Use as a context manager, or call :meth:`finish`.
    """

    def __init__(self, session_dir: str | Path, *, meta: dict[str, Any] | None = None,
                 session_id: str | None = None, clock: Clock | None = None,
                 queue_size: int = 20000, flush_interval_s: float = 0.5,
                 chunk_size_bytes: int = 1 << 20, control_timeout_s: float = 10.0,
                 resume: bool = False, attempt_of: Callable[[int], int | None] | None = None):
        self.dir = Path(session_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.path = self.dir / MCAP_NAME
        previous = previous_recording(self.dir) if resume else None
        if self.path.exists():
            raise RecordingError(f"{self.path} already exists: recover it or use a new session")
        self.session_id = session_id or self.dir.name
        self.clock = clock or RealClock()
        self.offset_ns = epoch_anchor_ns(self.clock)
        self.flush_interval_s = flush_interval_s
        self.control_timeout_s = control_timeout_s
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._lock = threading.Lock()
        self._dropped = 0
        self._drops_noted = 0
        self.written = 0
        self.errors = 0
        self.last_error: str | None = None
        self.cpu_s = 0.0
        """CPU seconds the writer thread has used (updated at each flush)."""
        self._trial: int | None = None
        self._order: list[int] = []
        self._attempts: dict[int, int] = {}
        """The attempt number each trial's latest ``trial_start`` carried."""
        self._attempt_of = attempt_of
        self._pm_open: dict[int, list[tuple]] = {}
        """pm table rows of each trial started and not yet ended (its current attempt)."""
        self._pm_ended: list[tuple[int, list[tuple]]] = []
        """Rows of trials that ended since the last export, for their part files."""
        self._event_rows: list[tuple] = []
        self._finished = False
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
        self._mcap = Writer(self._file, chunk_size=chunk_size_bytes,
                            compression=CompressionType.LZ4)
        self._mcap.start(profile=PROFILE, library="aerosafe_daq")
        self._audio = TrialAudio(self.dir)
        self._tables = SessionTables(self.dir, self.session_id)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self._subscribers: list[Callable[[Message], None]] = []
        if previous is not None:
            self._carry_over(previous)
        self._mcap.flush()
        start_ns = self.now_ns()
        self.meta = session_meta(self.session_id, meta or {}, start_ns=start_ns,
                                 anchor_offset_ns=self.offset_ns)
        if resume:
            self.meta = self._resumed_meta(start_ns)
        write_json_atomic(self.meta, self.dir / SESSION_NAME)
        self._thread = threading.Thread(target=self._run, name=f"recorder-{self.session_id}",
                                        daemon=True)
        self._thread.start()

    def _carry_over(self, previous: Path) -> None:
        """Copy a resumed session's earlier recording into the new file, then drop it."""
        rows = Rows()
        for schema, encoding, topic, log_ns, publish_ns, data in messages_of(previous):
            kind = _kind_of(topic)
            if kind is None:
                continue  # not a topic this recorder writes
            data = upgrade(schema, encoding, data, log_ns)
            if publish_ns < EPOCH_FLOOR_NS:  # an older recording's monotonic stamp
                publish_ns = log_ns
            self._add(kind, topic, log_ns, publish_ns, data)
            rows.add(topic, log_ns, data, SCHEMAS[kind]["title"])
        self._event_rows = rows.events
        self._pm_ended = finished_trial_rows(rows.pm, rows.events)  # the rest run again
        self._order = [r[1] for r in rows.events if r[2] == "engine" and r[3] == "trial_start"]
        self._attempts = {k: v["attempts"] for k, v in trial_records(rows.events).items()}
        self._keep_longer_tables(len(rows.pm))
        self._mcap.flush()
        self._file.flush()
        os.fsync(self._file.fileno())
        previous.unlink()

    def _keep_longer_tables(self, carried_pm: int) -> None:
        """Keep the folder's tables under ``previous/`` when they hold more PM rows than the
        earlier recording gave back (a damaged recording whose tables ``recover`` kept): the
        tables this run writes come from the recording, and would drop those rows."""
        from .install import Previous

        pm = self.dir / PM_NAME
        try:
            rows = pq.ParquetFile(pm).metadata.num_rows if pm.is_file() else 0
        except Exception:  # noqa: BLE001 - an unreadable table: kept as well
            rows = carried_pm + 1
        if rows <= carried_pm:
            return
        previous = Previous(self.dir)
        for name in (PM_NAME, EVENTS_NAME, TRIALS_NAME):
            if (self.dir / name).is_file():
                kept = previous.keep(self.dir / name, name)
        log.warning("%s: the tables held %d PM rows, the recording %d; the tables are kept in "
                    "%s", self.dir, rows, carried_pm, kept.parent)

    def _resumed_meta(self, start_ns: int) -> dict[str, Any]:
        """session.json of a resumed session: its first run's, with this run appended."""
        try:
            first = read_json_object(self.dir / SESSION_NAME, MAX_JSON_BYTES)
        except OSError:  # FileProblem among them: missing, not JSON, not an object
            return self.meta
        runs = list(first.get("runs") or [{"start": first.get("start"),
                                           "clock": first.get("clock"),
                                           "software": first.get("software")}])
        runs.append({"start": self.meta["start"], "start_ns": start_ns,
                     "clock": self.meta.get("clock"), "resume": True,
                     "software": self.meta["software"]})
        # the top-level software stays the first run's; each run keeps its own in runs[]
        return session_meta(self.session_id, {**first, "runs": runs, "end": None})

    # -- time ------------------------------------------------------------------------------
    def epoch_ns(self, host_ns: int) -> int:
        """Session epoch ns (UTC) of a host ``monotonic_ns`` stamp."""
        return int(host_ns) + self.offset_ns

    def now_ns(self) -> int:
        return self.epoch_ns(self.clock.monotonic_ns())

    # -- producers: never block --------------------------------------------------------------
    def pm(self, sensor: str, sample: PmSample, *, device_ns: int | None = None) -> bool:
        """Queue one SPS30 reading; False when dropped (queue full or recorder finished)."""
        return self._offer(("pm", sensor, sample, self._trial, device_ns))

    def audio(self, mic: str, block: AudioBlock, samplerate: int) -> bool:
        """Queue one audio block (copied now, so the caller may reuse its buffer)."""
        data = encode_audio(block, samplerate, epoch_ns=self.epoch_ns(block.adc_ns))
        return self._offer(("audio", mic, data, block.adc_ns, samplerate, self._trial))

    def event(self, source: str, kind: str, value: Any = None, *, trial: int | None = None,
              host_ns: int | None = None) -> bool:
        """Queue one event (relay, rover, purifier, ac, prompt, interlock...)."""
        host_ns = self.clock.monotonic_ns() if host_ns is None else host_ns
        trial = self._trial if trial is None else trial
        return self._offer(("event", source, kind, value, trial, host_ns))

    def pose(self, agent: str, pose: Pose, *, host_ns: int | None = None) -> bool:
        """Queue one pose of a rover."""
        host_ns = self.clock.monotonic_ns() if host_ns is None else host_ns
        return self._offer(("pose", agent, pose, host_ns))

    def subscribe(self, callback: Callable[[Message], None]) -> None:
        """Call ``callback(message)`` with each message once it is in the MCAP (not the ones a
        resumed session carries over). It runs on the writer thread, so it must be quick; if it
        raises, the error is counted (``stats``) and it is called no more."""
        self._subscribers.append(callback)

    @property
    def dropped(self) -> int:
        return self._dropped

    @property
    def stats(self) -> dict[str, Any]:
        """Counters: written, dropped, errors, queued, last_error, cpu_s (writer thread)."""
        return {"written": self.written, "dropped": self._dropped, "errors": self.errors,
                "queued": self._queue.qsize(), "last_error": self.last_error,
                "cpu_s": self.cpu_s}

    def _offer(self, item: tuple) -> bool:
        if not self._finished:
            try:
                self._queue.put_nowait(item)
                return True
            except queue.Full:
                pass
        with self._lock:
            self._dropped += 1
        return False

    # -- control: the engine's calls, which wait (bounded) ----------------------------------
    def begin_trial(self, trial: Any, *, host_ns: int | None = None) -> None:
        """Start ``trial`` (a ``protocol.plan.Trial``): later samples belong to it.

        The ``trial_start`` event's value is ``trial.to_dict()`` with its ``attempt``: the
        number ``attempt_of(index)`` gives (the ledger's), else one more than the recording
        holds; the tables keep each trial's highest-numbered attempt.
        """
        index = int(trial.index)
        host_ns = self.clock.monotonic_ns() if host_ns is None else host_ns
        attempt = self._attempts.get(index, 0) + 1
        given = self._attempt_of(index) if self._attempt_of is not None else None
        if given is not None:
            attempt = max(attempt, int(given))
        self._attempts[index] = attempt
        self._trial = index  # before the event: no sample of this trial goes untagged
        self._control(("event", "engine", "trial_start", {**trial.to_dict(), "attempt": attempt},
                       index, host_ns))
        self._order.append(index)

    def mark_cough(self, *, host_ns: int | None = None, number: int = 1) -> None:
        """A cough's valve opened; the trial's first one is ``t = 0``."""
        host_ns = self.clock.monotonic_ns() if host_ns is None else host_ns
        self._control(("event", "engine", "cough", {"number": number}, self._trial, host_ns))

    def end_trial(self, trial_index: int, status: str = "done", *,
                  conditions: dict[str, Any] | None = None, host_ns: int | None = None) -> None:
        """End a trial and export the Parquet tables of everything recorded so far.

        ``conditions`` overrides trial columns decided live (``purifier_row``, ``purifier_col``
        for a policy placement, say).
        """
        host_ns = self.clock.monotonic_ns() if host_ns is None else host_ns
        value = {"status": status, "conditions": dict(conditions or {})}
        self._control(("event", "engine", "trial_end", value, int(trial_index), host_ns))
        if self._trial == trial_index:
            self._trial = None
        self.export()

    def export(self) -> None:
        """Write pm, events and trials Parquet tables (each whole, then renamed)."""
        snap = _Snapshot()
        self._control(("export", snap))
        if not snap.done.wait(self.control_timeout_s):
            raise RecordingError(f"{self.path}: writer did not answer within "
                                 f"{self.control_timeout_s:g} s; tables not exported")
        self._tables.add_finished(snap.ended, snap.events)
        self._tables.write(snap.open, snap.events, open_status="running")

    def update_meta(self, **fields: Any) -> None:
        """Merge ``fields`` into session.json and rewrite it atomically."""
        self.meta = session_meta(self.session_id, {**self.meta, **fields})
        write_json_atomic(self.meta, self.dir / SESSION_NAME)

    def finish(self) -> None:
        """Drain the queue, write tables, finish the MCAP (session.json as its ``session``
        metadata, summary and index) and write session.json."""
        if self._finished:
            return
        try:
            self._queue.put(_STOP, timeout=self.control_timeout_s)
        except queue.Full as exc:
            raise RecordingError(f"{self.path}: writer queue stuck full; cannot finish") from exc
        self._finished = True
        self._thread.join(self.control_timeout_s + 30)
        if self._thread.is_alive():
            raise RecordingError(f"{self.path}: writer thread did not stop; MCAP left unfinished")
        self._tables.add_finished(self._pm_ended, self._event_rows)
        self._pm_ended = []
        self._tables.write([r for rows in self._pm_open.values() for r in rows],
                           self._event_rows, open_status="unfinished")
        self._tables.close()
        end = self.now_ns()
        self.meta = session_meta(self.session_id, {
            **self.meta, "end": iso_utc(end), "end_ns": end, "order": list(self._order),
            "recording": {"messages": self.written, "dropped": self._dropped,
                          "errors": self.errors, "last_error": self.last_error}})
        self._safe(lambda: self._mcap.add_metadata(METADATA_NAME, session_metadata(self.meta)))
        self._safe(self._mcap.finish)
        self._safe(self._file.close)
        write_json_atomic(self.meta, self.dir / SESSION_NAME)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def _control(self, item: tuple) -> None:
        if self._finished or not self._thread.is_alive():
            raise RecordingError(f"{self.path}: recorder already finished")
        try:
            self._queue.put(item, timeout=self.control_timeout_s)
        except queue.Full as exc:
            raise RecordingError(f"{self.path}: writer queue full for "
                                 f"{self.control_timeout_s:g} s (disk stalled?)") from exc

    # -- the writer thread ------------------------------------------------------------------
    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_interval_s
        while True:
            try:
                item = self._queue.get(timeout=max(0.0, next_flush - time.monotonic()))
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                try:
                    self._handle(item)
                except Exception as exc:  # a failing write must not kill acquisition
                    self.errors += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
            if time.monotonic() >= next_flush:
                self._safe(self._note_drops)
                self._safe(self._mcap.flush)
                self.cpu_s = time.thread_time()
                next_flush = time.monotonic() + self.flush_interval_s
        self._safe(self._note_drops)
        self._safe(self._audio.close)
        self._safe(self._mcap.flush)  # finish() ends the file once it has the final meta
        self.cpu_s = time.thread_time()

    def _safe(self, fn) -> None:
        try:
            fn()
        except Exception as exc:
            self.errors += 1
            self.last_error = f"{type(exc).__name__}: {exc}"

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "pm":
            _, sensor, s, trial, device_ns = item
            body = {**s.values(), "host_ns": int(s.host_ns), "status": int(s.status),
                    "trial": trial}
            if device_ns is not None:  # a remote reading: the node's stamp and the offset
                body |= {"node_ns": int(device_ns),
                         "clock_offset_ns": int(getattr(s, "offset_ns", 0)),
                         "node": getattr(s, "node", "")}
            log = self.epoch_ns(s.host_ns)
            publish = log if device_ns is None else self.epoch_ns(
                int(device_ns) - int(getattr(s, "offset_ns", 0)))  # the node's own stamp
            self._add("pm", f"/pm/{sensor}", log, publish, to_json(body), body)
            if trial is not None:
                self._pm_open.setdefault(trial, []).append(
                    (sensor, trial, log, tuple(float(body[k]) for k in PM_FIELDS)))
        elif kind == "event":
            _, source, ev_kind, value, trial, host_ns = item
            self._write_event(source, ev_kind, value, trial, host_ns)
            if source == "engine" and ev_kind == "trial_start":
                self._pm_open[trial] = []  # a trial run again keeps its last attempt
                self._audio.begin_trial(trial)
            elif source == "engine" and ev_kind == "trial_end":
                self._pm_ended.append((trial, self._pm_open.pop(trial, [])))
                self._audio.end_trial(trial)
        elif kind == "audio":
            _, mic, data, adc_ns, samplerate, trial = item
            decoded = (decode_audio(data, MESSAGE_ENCODING)
                       if trial is not None or self._subscribers else None)
            log = self.epoch_ns(adc_ns)
            self._add("audio", f"/audio/{mic}", log, log, data, decoded)
            if trial is not None:
                self._audio.write(mic, trial, decoded["frames"], samplerate)

        elif kind == "pose":
            _, agent, p, host_ns = item
            log = self.epoch_ns(host_ns)
            message = pose_message(p, log, host_ns)
            self._add("pose", f"/pose/{agent}", log, log, to_json(message), message)
        elif kind == "export":
            snap = item[1]
            try:
                self._mcap.flush()
            finally:
                snap.ended, self._pm_ended = self._pm_ended, []
                snap.open = [r for rows in self._pm_open.values() for r in rows]
                snap.events = list(self._event_rows)
                snap.done.set()

    def _write_event(self, source: str, kind: str, value: Any, trial: int | None,
                     host_ns: int) -> None:
        log = self.epoch_ns(host_ns)
        body = event_message(source, kind, value, trial, host_ns, log)
        self._add("events", "/events", log, log, to_json(body), body)
        self._event_rows.append((log, trial, source, kind, value))

    def _note_drops(self) -> None:
        total = self._dropped
        if total > self._drops_noted:
            delta, self._drops_noted = total - self._drops_noted, total
            self._write_event("recorder", "dropped", {"count": delta, "total": total},
                              self._trial, self.clock.monotonic_ns())

    def _add(self, schema: str, topic: str, log_ns: int, publish_ns: int, data: bytes,
             decoded: Any = None) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(schema, topic)
        seq = self._sequence[channel]
        self._sequence[channel] = seq + 1
        self._mcap.add_message(channel, log_time=int(log_ns), publish_time=int(publish_ns),
                               sequence=seq, data=data)
        self.written += 1
        if self._subscribers and decoded is not None:
            self._notify(Message(topic, int(log_ns), int(publish_ns), seq, decoded))

    def _notify(self, message: Message) -> None:
        for callback in list(self._subscribers):
            try:
                callback(message)
            except Exception as exc:  # a broken viewer must not cost the recording
                self._subscribers.remove(callback)
                self.errors += 1
                self.last_error = f"subscriber {callback!r}: {type(exc).__name__}: {exc}"

    def _register(self, schema: str, topic: str) -> int:
        if schema not in self._schemas:
            self._schemas[schema] = self._mcap.register_schema(
                SCHEMAS[schema]["title"], SCHEMA_ENCODING, to_json(SCHEMAS[schema]))
        channel = self._mcap.register_channel(topic, MESSAGE_ENCODING, self._schemas[schema])
        self._channels[topic] = channel
        self._sequence[channel] = 0
        return channel


def _kind_of(topic: str) -> str | None:
    for prefix, kind in (("/pm/", "pm"), ("/pose/", "pose"), ("/audio/", "audio")):
        if topic.startswith(prefix):
            return kind
    return "events" if topic == "/events" else None

