"""``aerosafe node``: the devices of one host, served to engines elsewhere through the broker.

A :class:`NodeServer` opens the devices its profile names (any driver, real or sim), reads its
sensors once a second on its own clock and publishes every reading, runs the commands engines
send (relay set/pulse, rover goto/pose/stop/ping, purifier set/status, AC set, sensor clean)
and answers each, and answers clock probes at once, so an engine can measure the offset
between the two clocks and the round trip.

Safety does not depend on the network: when the broker has been gone for ``grace_s`` the node
switches every relay off itself; when an engine that switched a relay on goes offline (its
will), that relay goes off at once. Each relay's own watchdog (``max_on``) still holds.

Only sealed commands run (``remote.wire``: the lab's node key, this boot, a sequence number
not seen before); any other is dropped with one line in the log. Everything the node says is
sealed with the same key.

Readings are kept for ``replay_s``: an engine that sees a gap in a sensor's sequence numbers
(a broker restart, a reconnect) asks for the missing ones again, so no reading taken while the
broker was away is lost.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, is_dataclass
from typing import Any

from ..clock import RealClock
from ..datatypes import PmSample
from ..devices.base import DeviceError, DeviceNotConnectedError
from ..devices.registry import kind_of
from ..orchestrator.acquisition import Acquisition
from . import wire

DEFAULT_GRACE_S = 5.0
REPLAY_S = 900.0
"""How many seconds of readings a node keeps to send again."""
OPS: dict[str, tuple[str, ...]] = {
    "sensor": ("clean",),
    "relay": ("set", "pulse"),
    "rover": ("goto", "pose", "stop", "ping"),
    "purifier": ("set", "status"),
    "ac": ("set",),
}
"""The commands each kind of device takes over the broker."""


def to_wire(value: Any) -> Any:
    """A device method's answer as JSON (a Pose or PurifierStatus as an object)."""
    if is_dataclass(value) and not isinstance(value, type):
        return {k: to_wire(v) for k, v in asdict(value).items()}
    if isinstance(value, tuple):
        return list(value)
    return value


class NodeServer:
    """Serve ``devices`` (role -> opened device) as node ``name`` on the broker of ``config``.

    ``log(line)`` gets what an operator at the node should see (online, offline, safety
    actions, failures). ``clock`` stamps the readings (the host's monotonic clock).
    """

    def __init__(self, name: str, devices: dict[str, Any], config: wire.BrokerConfig, *,
                 grace_s: float = DEFAULT_GRACE_S, clock: Any = None,
                 silent_limits: dict[str, float] | None = None,
                 log: Callable[[str], None] = print, replay_s: float = REPLAY_S):
        self.name = wire.check_name(name)
        if config.key is None:
            raise DeviceError(f"node {name}: no node key, so no engine could command it: "
                              f"{wire.KEY_HINT}, or give --key-file")
        self.key: bytes = config.key
        self.devices, self.config, self.grace_s = devices, config, float(grace_s)
        self.clock = clock or RealClock()
        self.log = log
        self.boot = uuid.uuid4().hex[:12]
        """Changes at each start: an engine tells a restarted node from a reconnected one."""
        self.kinds = {role: kind_of(role) for role in devices}
        unserved = [r for r, k in self.kinds.items() if k not in OPS]
        if unserved:
            raise DeviceError(f"node {name}: {', '.join(unserved)} cannot be served over the "
                              "broker (a microphone streams too much: record it on its host)")
        self._seq = dict.fromkeys(devices, 0)
        keep = max(1, int(replay_s))
        self._kept: dict[str, deque[tuple[int, bytes]]] = {
            role: deque(maxlen=keep) for role, kind in self.kinds.items() if kind == "sensor"}
        self._lock = threading.Lock()
        self._lost_since: float | None = time.monotonic()
        self._senders: dict[str, wire.SeqWindow] = {}
        """Command sender -> the sequence numbers it used (replays are refused)."""
        self._relays_on: dict[str, str] = {}
        """Relay role -> the engine that switched it on."""
        self._safety_off: dict[str, dict[str, Any]] = {}
        """Relay role -> when (node ns) and why this node switched it off by itself, until an
        engine switches it again; in the retained status, so an engine that was away when the
        event went out still learns of it."""
        self._pool = ThreadPoolExecutor(max_workers=8, thread_name_prefix=f"node-{name}")
        self._stop = threading.Event()
        self._status_topic = wire.node_topic(self.name, "status")
        self.client = wire.new_client(
            config, f"aerosafe-node-{self.name}-{self.boot}", will_topic=self._status_topic,
            will=self._sealed_will())
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        self.client.message_callback_add(wire.node_topic(self.name, "cmd"), self._on_command)
        self.client.message_callback_add(f"{wire.ROOT}/engine/+/status", self._on_engine)
        sensors = {role.partition(".")[2]: dev for role, dev in devices.items()
                   if self.kinds[role] == "sensor"}
        limits = silent_limits or {}
        self._acq = Acquisition(sensors, self.clock, threaded=True, silent_limits=limits,
                                on_sample=self._publish_sample, on_error=self._sensor_error)
        self._serving = False
        """Set once the name is checked: from then on each (re)connect says ``online``."""

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self, timeout_s: float = 10.0) -> None:
        """Connect (waiting up to ``timeout_s`` for the broker), then serve in the background."""
        wire.connect(self.client, self.config, timeout_s)
        other = self._namesake()
        if other is not None:
            self.client.disconnect()
            self.client.loop_stop()
            raise DeviceError(f"node {self.name}: another node of that name is online on "
                              f"{self.config.url} ({other}); give this one another --name")
        self._serving = True
        subscribed = threading.Event()
        self.client.on_subscribe = lambda *_: subscribed.set()
        self._serve(self.client)
        # served means a command sent now is heard: the broker has taken the subscription
        if not subscribed.wait(timeout_s):
            self.log(f"node {self.name}: the broker did not confirm the subscription to its "
                     f"commands within {timeout_s:g} s")
        self.client.on_subscribe = None
        self._acq.start()
        threading.Thread(target=self._watch, name=f"node-{self.name}-safety",
                         daemon=True).start()

    def close(self) -> None:
        """Relays off, the devices left as their drivers leave them, ``offline`` said."""
        self._stop.set()
        self._acq.stop()
        self._relays_off("the node is stopping")
        with contextlib.suppress(Exception):
            info = self._publish(self._status_topic, self._status("offline", reason="stopped"),
                                 retain=True)
            if self.client.is_connected():
                info.wait_for_publish(timeout=2.0)
        self.client.disconnect()
        self.client.loop_stop()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> NodeServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the connection ----------------------------------------------------------------------
    def _publish(self, topic: str, message: dict[str, Any], *, retain: bool = False,
                 client: Any = None) -> Any:
        """Publish ``message`` sealed with the node key (at QoS 1)."""
        return (client or self.client).publish(topic, wire.seal(self.key, topic, message),
                                               qos=wire.QOS, retain=retain)

    def _sealed_will(self) -> dict[str, Any]:
        will = self._status("offline", reason="lost")
        return {**will, wire.MAC_FIELD: wire.mac_of(self.key, self._status_topic, will)}

    def _status(self, state: str, reason: str = "") -> dict[str, Any]:
        with self._lock:
            safety_off = {role: dict(off) for role, off in self._safety_off.items()}
        return {"schema": wire.SCHEMA, "node": self.name, "state": state, "reason": reason,
                "boot": self.boot, "host": socket.gethostname(), "pid": os.getpid(),
                "safety_off": safety_off,
                "devices": {role: {"kind": kind, **self.devices[role].describe().to_dict()}
                            for role, kind in self.kinds.items()}}

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        with self._lock:
            lost, self._lost_since = self._lost_since, None
        if self._serving:  # a reconnect; the first connect serves once the name is checked
            self._serve(client)
            self.log(f"node {self.name}: broker {self.config.url} back after "
                     f"{time.monotonic() - lost:.1f} s" if lost else f"node {self.name}: back")

    def _serve(self, client) -> None:
        client.subscribe([(wire.node_topic(self.name, "cmd"), wire.QOS),
                          (f"{wire.ROOT}/engine/+/status", wire.QOS)])
        self._publish(self._status_topic, self._status("online"), retain=True, client=client)

    def _namesake(self, wait_s: float = 0.5) -> str | None:
        """Another live node of this name on the broker ("host H, pid P"), or None. A retained
        ``online`` of another boot may be stale (a broker that kept it while the node died):
        that node must answer a clock probe to count."""
        seen: dict[str, Any] = {}
        got, answered = threading.Event(), threading.Event()
        me = f"node-{self.boot}"

        def status(client, userdata, message) -> None:
            body = wire.decode(message.payload) or {}
            if wire.verified(self.key, message.topic, body):
                seen.update(body)
            got.set()

        def reply(client, userdata, message) -> None:
            if wire.verified(self.key, message.topic, wire.decode(message.payload) or {}):
                answered.set()

        reply_topic = wire.node_topic(self.name, "reply", me)
        self.client.message_callback_add(self._status_topic, status)
        self.client.message_callback_add(reply_topic, reply)
        try:
            self.client.subscribe([(self._status_topic, wire.QOS), (reply_topic, wire.QOS)])
            got.wait(wait_s)  # a retained status comes at once, if there is one
            if seen.get("state") != "online" or seen.get("boot") == self.boot:
                return None
            self._publish(wire.node_topic(self.name, "cmd"), {
                "id": "namesake", "from": me, "op": "clock", "boot": seen.get("boot"),
                "seq": 1})
            if not answered.wait(2.0):
                return None
            return f"host {seen.get('host', '?')}, pid {seen.get('pid', '?')}"
        finally:
            self.client.unsubscribe([self._status_topic, reply_topic])
            self.client.message_callback_remove(self._status_topic)
            self.client.message_callback_remove(reply_topic)

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:
        with self._lock:
            if self._lost_since is None:
                self._lost_since = time.monotonic()
        if not self._stop.is_set():
            self.log(f"node {self.name}: lost the broker {self.config.url} ({reason_code}); "
                     f"relays go off after {self.grace_s:g} s without it")

    def _watch(self) -> None:
        """The safety rule: no broker for ``grace_s``, every relay off."""
        while not self._stop.wait(0.1):
            with self._lock:
                lost = self._lost_since
            if lost is not None and time.monotonic() - lost >= self.grace_s and self._relays_on:
                self._relays_off(f"no broker for {self.grace_s:g} s")

    def _relays_off(self, why: str, only_of: str | None = None) -> None:
        for role, kind in self.kinds.items():
            if kind != "relay":
                continue
            with self._lock:
                owner = self._relays_on.get(role)
                if only_of is not None and owner != only_of:
                    continue
                was_on = self._relays_on.pop(role, None) is not None
            try:
                self.devices[role].set(False)
            except DeviceError as exc:
                self.log(f"node {self.name}: {role} could not be switched off: {exc}")
                continue
            if was_on:
                self.log(f"node {self.name}: {role} off ({why})")
                node_ns = self.clock.monotonic_ns()
                with self._lock:
                    self._safety_off[role] = {"node_ns": node_ns, "why": why}
                self._event("relay off", role, why, node_ns)
                if self.client.is_connected():  # else the status says it at the reconnect
                    with contextlib.suppress(Exception):
                        self._publish(self._status_topic, self._status("online"), retain=True)

    def _event(self, kind: str, role: str, message: str, node_ns: int | None = None) -> None:
        with contextlib.suppress(Exception):
            self._publish(wire.node_topic(self.name, "event"), {
                "kind": kind, "role": role, "message": message,
                "node_ns": self.clock.monotonic_ns() if node_ns is None else node_ns,
                "boot": self.boot})

    # ---- readings ----------------------------------------------------------------------------
    def _publish_sample(self, sensor: str, sample: PmSample) -> None:
        role = f"sensors.{sensor}"
        topic = wire.node_topic(self.name, "pm", role)
        with self._lock:
            self._seq[role] += 1
            seq = self._seq[role]
            payload = wire.seal(self.key, topic, {
                "seq": seq, "boot": self.boot, "node_ns": sample.host_ns,
                "status": sample.status, "values": sample.values()})
            self._kept[role].append((seq, payload))
        if self.client.is_connected():  # else it is sent again on request (replay)
            self.client.publish(topic, payload, qos=wire.QOS)

    def _sensor_error(self, sensor: str, message: str | None) -> None:
        role = f"sensors.{sensor}"
        if message:
            self.log(f"node {self.name}: {role}: {message}")
        self._event("error" if message else "back", role, message or "")

    def _replay(self, role: str, after: int, before: int) -> int:
        with self._lock:
            kept = [p for s, p in self._kept.get(role, ()) if after < s < before]
        for payload in kept:
            self.client.publish(wire.node_topic(self.name, "pm", role), payload, qos=wire.QOS)
        return len(kept)

    # ---- commands ----------------------------------------------------------------------------
    def _on_message(self, client, userdata, message) -> None:
        """Anything else on a subscribed topic: ignored."""

    def _on_engine(self, client, userdata, message) -> None:
        body = wire.decode(message.payload) or {}
        if body.get("state") == "offline":
            engine = message.topic.split("/")[2]
            self._relays_off(f"engine {engine} went offline", only_of=engine)

    def _on_command(self, client, userdata, message) -> None:
        received_ns = self.clock.monotonic_ns()
        body = wire.decode(message.payload)
        if body is None or not isinstance(body.get("id"), str) \
                or not isinstance(body.get("from"), str):
            self.log(f"node {self.name}: a command that is not a JSON object with id and from "
                     f"({message.payload[:60]!r}); ignored")
            return
        if not self._admitted(message.topic, body):
            return
        reply = wire.node_topic(self.name, "reply", body["from"])
        op = body.get("op")
        if op == "clock":  # answered here, on the network thread: the probe measures the wire
            self._publish(reply, {"id": body["id"], "ok": True,
                                  "result": {"node_ns": received_ns}}, client=client)
            return
        if op == "replay":
            args = body.get("args") or {}
            n = self._replay(str(args.get("role")), int(args.get("after", 0)),
                             int(args.get("before", 1 << 62)))
            self._publish(reply, {"id": body["id"], "ok": True, "result": n}, client=client)
            return
        self._pool.submit(self._run, body, reply, received_ns)

    def _admitted(self, topic: str, body: dict[str, Any]) -> bool:
        """Whether a command may run: sealed with our key, for this boot, not seen before.
        Each refusal is one line of the log (never the key, nor the MAC); a command of another
        boot is answered so, since its sender holds the key and waits."""
        what = f"command {str(body['id'])[:20]!r} from {body['from'][:40]!r}"
        if not wire.verified(self.key, topic, body):
            why = "has no MAC" if wire.MAC_FIELD not in body else "has a wrong MAC"
            self.log(f"node {self.name}: {what} {why} (not sealed with this lab's node key); "
                     "ignored")
            return False
        seq = body.get("seq")
        if body.get("boot") != self.boot or not isinstance(seq, int) or isinstance(seq, bool):
            self.log(f"node {self.name}: {what} is for another run of this node (boot "
                     f"{str(body.get('boot'))[:12]!r}, this is {self.boot}); ignored")
            self._publish(wire.node_topic(self.name, "reply", body["from"]), {
                "id": body["id"], "ok": False, "error": wire.error_payload(DeviceNotConnectedError(
                    f"node {self.name} restarted (boot {self.boot}): the command was not run"))})
            return False
        with self._lock:
            fresh = self._senders.setdefault(body["from"], wire.SeqWindow()).fresh(seq)
        if not fresh:
            self.log(f"node {self.name}: {what} repeats seq {seq} (a replay, or QoS 1 sending it "
                     "twice); not run again")
        return fresh

    def _run(self, body: dict[str, Any], reply: str, received_ns: int) -> None:
        answer: dict[str, Any] = {"id": body["id"], "received_ns": received_ns}
        try:
            answer |= {"ok": True, "result": to_wire(self._execute(body))}
        except Exception as exc:  # every failure goes back to the engine, named
            answer |= {"ok": False, "error": wire.error_payload(exc)}
        answer["done_ns"] = self.clock.monotonic_ns()
        self._publish(reply, answer)

    def _execute(self, body: dict[str, Any]) -> Any:
        role, op, args = body.get("role"), body.get("op"), body.get("args") or {}
        if role not in self.devices:
            raise DeviceError(f"node {self.name} has no device {role!r} (it has: "
                              f"{', '.join(self.devices)})")
        kind = self.kinds[role]
        if op not in OPS[kind] or not isinstance(args, dict):
            raise DeviceError(f"{role} ({kind}) takes {', '.join(OPS[kind])}, not {op!r}",
                              role=role)
        device = self.devices[role]
        if kind == "rover" and op == "goto":
            args = {**args, "cell": tuple(args["cell"])}
        result = getattr(device, op)(**args)
        if kind == "relay":
            with self._lock:
                if op == "set" and args.get("on"):
                    self._relays_on[role] = body["from"]
                else:
                    self._relays_on.pop(role, None)
                self._safety_off.pop(role, None)
        return result

