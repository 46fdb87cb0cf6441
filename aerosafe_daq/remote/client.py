"""``driver: node``: a device on another host, reached through the broker like a local one.

One :class:`NodeLink` per broker and process (shared by every remote device of a profile)
holds the paho client: it follows each node's retained status, takes in readings, matches
answers to the commands waiting for them, and measures each node's clock: ``offset`` = node
clock minus ours, from the probe of least round trip among :data:`PROBES`, again every
:data:`REPROBE_S`. A remote reading's ``host_ns`` is the node's stamp less that offset (the
session's clock); the node's own stamp and the offset ride along (:class:`RemotePmSample`).

A node that goes offline (its will, or its goodbye) makes its devices' :meth:`health` say so,
and the engine pauses naming it; commands to it fail at once. A reading sequence with a gap
(the broker restarted, a reconnect) makes the link ask the node for the missing readings.

Commands go out sealed with the lab's node key, naming the node's boot and a sequence number
(``remote.wire``); what nodes say is believed only with a valid MAC under the same key.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..devices.base import (
    PM_FIELDS,
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    PmSample,
    Pose,
    PurifierStatus,
)
from . import wire

log = logging.getLogger(__name__)
PROBES = 8
REPROBE_S = 30.0
CONNECT_TIMEOUT_S = 10.0
ONLINE_TIMEOUT_S = 10.0
"""How long opening a remote device waits for its node to say it is online."""
ERRORS = {cls.__name__: cls for cls in (DeviceError, DeviceNotConnectedError,
                                        DeviceTimeoutError)}


@dataclass(frozen=True)
class RemotePmSample(PmSample):
    """A reading taken on a node: ``host_ns`` is on the session clock, ``node_ns`` the node's
    own stamp, ``offset_ns`` the node-minus-session offset used between them."""

    node_ns: int = 0
    offset_ns: int = 0
    node: str = ""


@dataclass
class NodeState:
    name: str
    state: str = "unknown"
    """``online``, ``offline`` or ``unknown`` (not heard of yet, or the broker is gone)."""
    reason: str = ""
    boot: str = ""
    devices: dict[str, dict[str, Any]] = field(default_factory=dict)
    offset_ns: int | None = None
    rtt_ns: int | None = None
    probed_at: float = 0.0
    users: int = 0


@dataclass
class _Stream:
    """The readings of one remote sensor not yet read by the engine."""

    queue: deque = field(default_factory=deque)
    boot: str = ""
    last: int = 0
    missing: set[int] = field(default_factory=set)


class _Pending:
    def __init__(self) -> None:
        self.done = threading.Event()
        self.answer: dict[str, Any] | None = None
        self.t0_ns = time.monotonic_ns()
        self.t2_ns = 0


class NodeLink:
    """The engine's connection to one broker (see the module docstring)."""

    _links: dict[str, NodeLink] = {}
    _links_lock = threading.Lock()

    @classmethod
    def shared(cls, config: wire.BrokerConfig) -> NodeLink:
        """The process's link to ``config``'s broker, connected on first use."""
        with cls._links_lock:
            link = cls._links.get(config.url)
            if link is None or link.closed:
                link = cls._links[config.url] = cls(config)
            link._users += 1
            return link

    def __init__(self, config: wire.BrokerConfig, engine_id: str | None = None):
        self.config = config
        self.engine_id = engine_id or f"engine-{uuid.uuid4().hex[:12]}"
        self.nodes: dict[str, NodeState] = {}
        self.listeners: list[Callable[[str, str, Any, int | None], None]] = []
        """``(source, kind, value, host_ns)`` of what happens to nodes: online, offline,
        clock, their events; ``host_ns`` on our clock when the node stamped it, else None."""
        self.relays_off: dict[tuple[str, str], int] = {}
        """(node, relay role) -> our monotonic ns when the node said it switched it off."""
        self._offs_told: set[tuple[str, str, Any]] = set()
        self.garbage = 0
        """Messages that were not JSON objects (counted, dropped)."""
        self.unauthenticated = 0
        """Messages on a node's topics without a valid MAC under the node key (dropped)."""
        if config.key is None:
            raise DeviceError(f"broker {config.url}: no node key to talk to nodes with: "
                              f"{wire.KEY_HINT}")
        self.key: bytes = config.key
        self.closed = False
        self._users = 0
        self._lock = threading.Lock()
        self._streams: dict[tuple[str, str], _Stream] = {}
        self._pending: dict[str, _Pending] = {}
        self._ids = itertools.count(1)
        self._send_lock = threading.Lock()
        """Sequence numbers go out in the order they are taken."""
        self._was_connected = False
        self._status_topic = wire.engine_topic(self.engine_id)
        self.client = wire.new_client(config, f"aerosafe-{self.engine_id}",
                                      will_topic=self._status_topic,
                                      will={"state": "offline", "reason": "lost"},
                                      retain_will=False)
        # an engine's status is not retained: only a node listening now acts on its will
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        try:
            wire.connect(self.client, config, CONNECT_TIMEOUT_S)
        except DeviceError:
            self.closed = True
            raise
        self._prober = threading.Thread(target=self._reprobe, daemon=True,
                                        name="node-link-clock")
        self._prober.start()

    def release(self) -> None:
        """One device less; the last one closes the connection (saying ``offline``)."""
        with NodeLink._links_lock:
            self._users -= 1
            if self._users > 0:
                return
            NodeLink._links.pop(self.config.url, None)
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        with contextlib.suppress(Exception):
            self.client.publish(self._status_topic, wire.encode({"state": "offline"}),
                                qos=wire.QOS).wait_for_publish(timeout=1.0)
        self.client.disconnect()
        self.client.loop_stop()

    # ---- the connection ------------------------------------------------------------------------
    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        client.subscribe([(wire.node_topic("+", "status"), wire.QOS),
                          (wire.node_topic("+", "pm", "+"), wire.QOS),
                          (wire.node_topic("+", "event"), wire.QOS),
                          (wire.node_topic("+", "reply", self.engine_id), wire.QOS)])
        client.publish(self._status_topic, wire.encode({"state": "online"}), qos=wire.QOS)
        if self._was_connected:
            self._tell("broker", "back", self.config.url)
        self._was_connected = True

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:
        if self.closed:
            return
        with self._lock:
            for node in self.nodes.values():
                if node.state == "online":
                    node.state, node.reason = "unknown", "the broker connection is down"
        self._tell("broker", "lost", f"{self.config.url} ({reason_code})")

    def _tell(self, source: str, kind: str, value: Any, host_ns: int | None = None) -> None:
        for listener in list(self.listeners):
            try:
                listener(source, kind, value, host_ns)
            except Exception as exc:  # a listener (the recorder) must not stop the network
                log.warning("node link: a listener failed on %s %s: %s", source, kind, exc)

    # ---- messages ------------------------------------------------------------------------------
    def _on_message(self, client, userdata, message) -> None:
        arrived_ns = time.monotonic_ns()
        split = wire.split_node_topic(message.topic)
        body = wire.decode(message.payload)
        if split is None or body is None:
            self.garbage += 1
            return
        name, rest = split
        if not wire.verified(self.key, message.topic, body):
            self.unauthenticated += 1
            if self.unauthenticated == 1:
                log.warning("node link: a message on %s without a valid MAC (a node with "
                            "another key, or a client that is not a node); dropped",
                            message.topic)
            return
        try:
            if rest == ["status"]:
                self._status(name, body)
            elif rest[0] == "pm" and len(rest) == 2:
                self._reading(name, rest[1], body)
            elif rest[0] == "reply":
                self._answer(body, arrived_ns)
            elif rest == ["event"]:
                self._event(name, body, arrived_ns)
        except (KeyError, TypeError, ValueError):
            self.garbage += 1

    def _event(self, name: str, body: dict[str, Any], arrived_ns: int) -> None:
        """A node's event, stamped on our clock when the node's clock is known (an event of
        a broker outage arrives late, but keeps its time)."""
        kind, role = str(body.get("kind", "event")), str(body.get("role", ""))
        if kind == "relay off":
            self._relay_off(name, role, body, arrived_ns)
            return
        self._tell(f"nodes.{name}", kind, {"role": role, "message": body.get("message")},
                   self._our_ns(name, body))

    def _our_ns(self, name: str, body: dict[str, Any]) -> int | None:
        """A node's ``node_ns`` stamp of this boot on our clock; None when not known."""
        with self._lock:
            node = self.nodes.get(name)
            if node is None or node.offset_ns is None or body.get("boot", node.boot) != node.boot \
                    or not isinstance(body.get("node_ns"), int):
                return None
            return int(body["node_ns"]) - node.offset_ns

    def _relay_off(self, name: str, role: str, off: dict[str, Any], arrived_ns: int) -> None:
        """The node switched a relay off by itself: from its event, or from its status (the
        event may have gone out while this engine was away); told once."""
        host_ns = self._our_ns(name, off)
        key = (name, role, off.get("node_ns"))
        with self._lock:
            if key in self._offs_told:
                return
            self._offs_told.add(key)
            self.relays_off[(name, role)] = host_ns if host_ns is not None else arrived_ns
        self._tell(f"nodes.{name}", "relay off",
                   {"role": role, "message": off.get("message", off.get("why"))}, host_ns)

    def _status(self, name: str, body: dict[str, Any]) -> None:
        with self._lock:
            node = self.nodes.setdefault(name, NodeState(name))
            before, boot = node.state, node.boot
            node.state = str(body.get("state", "unknown"))
            node.reason = str(body.get("reason", ""))
            node.boot = str(body.get("boot", ""))
            node.devices = dict(body.get("devices") or {})
            if node.boot != boot:
                node.offset_ns = None  # another process: its clock is measured again
            schema = body.get("schema")
        if schema not in (None, wire.SCHEMA):
            node.state, node.reason = "offline", f"speaks message schema {schema}, not "\
                                                 f"{wire.SCHEMA}: run the same version"
        if node.state != before:
            self._tell(f"nodes.{name}", node.state, {"reason": node.reason, "boot": node.boot})
        for role, off in dict(body.get("safety_off") or {}).items():
            self._relay_off(name, role, {**off, "boot": node.boot}, time.monotonic_ns())
        if node.state == "online" and node.users and node.offset_ns is None:
            threading.Thread(target=self._probe_quietly, args=(name,), daemon=True).start()

    def _reading(self, name: str, role: str, body: dict[str, Any]) -> None:
        seq, boot = int(body["seq"]), str(body["boot"])
        values = body["values"]
        with self._lock:
            stream = self._streams.get((name, role))
            node = self.nodes.get(name)
            if stream is None or node is None or node.offset_ns is None:
                return  # nobody reads it, or the node's clock is not measured yet
            if boot != stream.boot:  # a restarted node: every reading of its new boot
                # (those sent while its clock was measured again are replayed); the first
                # node process seen: from now on, not its history
                stream.last = 0 if stream.boot else seq - 1
                stream.boot, stream.missing = boot, set()
            if seq <= stream.last and seq not in stream.missing:
                return  # seen already (at-least-once delivery, or a replay)
            gap = (stream.last, seq) if seq > stream.last + 1 else None
            if gap:
                stream.missing.update(range(gap[0] + 1, gap[1]))
            stream.missing.discard(seq)
            stream.last = max(stream.last, seq)
            offset = node.offset_ns
            node_ns = int(body["node_ns"])
            stream.queue.append(RemotePmSample(
                **{k: float(values[k]) for k in PM_FIELDS}, host_ns=node_ns - offset,
                status=int(body.get("status", 0)), node_ns=node_ns, offset_ns=offset,
                node=name))
        if gap:
            self.send(name, role, "replay", {"role": role, "after": gap[0], "before": gap[1]},
                      wait=False)

    def _answer(self, body: dict[str, Any], arrived_ns: int) -> None:
        with self._lock:
            pending = self._pending.get(str(body["id"]))
        if pending is None:
            return  # late, after its timeout
        pending.t2_ns, pending.answer = arrived_ns, body
        pending.done.set()

    # ---- what devices use ----------------------------------------------------------------------
    def node(self, name: str) -> NodeState:
        with self._lock:
            return self.nodes.setdefault(name, NodeState(name))

    def attach(self, name: str, role: str, timeout_s: float = ONLINE_TIMEOUT_S
               ) -> dict[str, Any]:
        """Wait for node ``name`` to be online with ``role``; its description of that device.
        Measures the node's clock the first time."""
        deadline = time.monotonic() + timeout_s
        while True:
            node = self.node(name)
            if node.state == "online":
                break
            if time.monotonic() >= deadline:
                why = f" ({node.reason})" if node.reason else ""
                state = "not online (never heard of)" if node.state == "unknown" \
                    and not node.reason else node.state
                raise DeviceNotConnectedError(
                    f"node {name!r} is {state}{why} on {self.config.url}: start "
                    f"`aerosafe node --name {name} --broker {self.config.url}` on its host")
            time.sleep(0.02)
        if role not in node.devices:
            raise DeviceNotConnectedError(f"node {name!r} has no device {role!r} (it serves: "
                                          f"{', '.join(node.devices) or 'nothing'})")
        with self._lock:
            node.users += 1
            if role.startswith("sensors."):
                self._streams.setdefault((name, role), _Stream())
        if node.offset_ns is None:
            self.probe(name)
        return node.devices[role]

    def detach(self, name: str, role: str) -> None:
        with self._lock:
            self._streams.pop((name, role), None)
            node = self.nodes.get(name)
            if node is not None:
                node.users -= 1

    def take(self, name: str, role: str) -> tuple[RemotePmSample | None, int]:
        """The oldest reading not yet taken of a remote sensor, and how many more wait."""
        with self._lock:
            stream = self._streams.get((name, role))
            if stream is None or not stream.queue:
                return None, 0
            return stream.queue.popleft(), len(stream.queue)

    def health(self, name: str) -> str | None:
        """None while node ``name`` is online; else why not, in a few words."""
        node = self.node(name)
        if node.state == "online":
            return None
        if not self.client.is_connected():
            return f"broker {self.config.url} unreachable (node {name})"
        return f"node {name} {node.state}" + (f" ({node.reason})" if node.reason else "")

    def send(self, name: str, role: str, op: str, args: dict[str, Any] | None = None, *,
             timeout_s: float = 5.0, wait: bool = True) -> Any:
        """Run ``op`` on the node's device ``role``; its result, or the node's error raised
        here as the same kind of DeviceError."""
        if self.closed:
            raise DeviceNotConnectedError(f"the link to {self.config.url} is closed", role=role)
        problem = self.health(name)
        if problem and wait:
            raise DeviceNotConnectedError(f"{problem}: {op} not sent", role=role)
        pending = _Pending()
        topic = wire.node_topic(name, "cmd")
        with self._send_lock:
            seq = next(self._ids)
            command_id = f"{seq}"
            if wait:
                with self._lock:
                    self._pending[command_id] = pending
            message = {"id": command_id, "from": self.engine_id, "role": role, "op": op,
                       "args": args or {}, "boot": self.node(name).boot, "seq": seq}
            payload = wire.seal(self.key, topic, message)
            pending.t0_ns = time.monotonic_ns()
            self.client.publish(topic, payload, qos=wire.QOS)
        if not wait:
            return None
        try:
            deadline = time.monotonic() + timeout_s
            while not pending.done.wait(min(0.1, max(0.0, deadline - time.monotonic()))):
                problem = self.health(name)
                if problem:  # it went away meanwhile: no answer will come (a goto, a pulse)
                    raise DeviceNotConnectedError(f"{problem} during {op}: no answer will "
                                                  "come", role=role)
                if time.monotonic() >= deadline:
                    raise DeviceTimeoutError(f"node {name} did not answer {op} within "
                                             f"{timeout_s:g} s (online)", role=role)
        finally:
            with self._lock:
                self._pending.pop(command_id, None)
        answer = pending.answer or {}
        if op == "clock":
            return pending.t0_ns, int(answer["result"]["node_ns"]), pending.t2_ns
        if not answer.get("ok"):
            error = answer.get("error") or {}
            cls = ERRORS.get(str(error.get("type")), DeviceError)
            text = str(error.get("message", "failed"))
            text = text.removeprefix(f"{role}: ")  # the role is named again by ``role=``
            raise cls(f"{text} (on node {name})", role=role)
        return answer.get("result")

    def probe(self, name: str, n: int = PROBES) -> tuple[int, int]:
        """Measure node ``name``'s clock: (offset ns, round trip ns) of the best of ``n``."""
        best: tuple[int, int] | None = None
        for _ in range(n):
            t0, t1, t2 = self.send(name, "", "clock", timeout_s=2.0)
            rtt, offset = t2 - t0, t1 - (t0 + t2) // 2
            if best is None or rtt < best[1]:
                best = (offset, rtt)
        assert best is not None
        with self._lock:
            node = self.nodes[name]
            node.offset_ns, node.rtt_ns, node.probed_at = best[0], best[1], time.monotonic()
        self._tell(f"nodes.{name}", "clock", {"broker": self.config.url, "boot": node.boot,
                                              "clock_offset_ns": best[0], "rtt_ns": best[1]})
        return best

    def _probe_quietly(self, name: str) -> None:
        with contextlib.suppress(DeviceError):
            self.probe(name)

    def _reprobe(self) -> None:
        while not self.closed:
            time.sleep(1.0)
            due = [n.name for n in list(self.nodes.values())
                   if n.users and n.state == "online"
                   and time.monotonic() - n.probed_at >= REPROBE_S]
            for name in due:
                self._probe_quietly(name)


def links(devices: dict[str, Any]) -> list[NodeLink]:
    """The broker links behind a set of opened devices (none on an all-local profile)."""
    found: list[NodeLink] = []
    for device in devices.values():
        link = getattr(device, "link", None)
        if isinstance(link, NodeLink) and link not in found:
            found.append(link)
    return found


# ---- the device proxies ---------------------------------------------------------------------
class NodeDevice(DeviceBase):
    """A remote device: ``settings.node`` serves it as ``settings.device``."""

    driver = "node"

    def __init__(self, role: str, settings: Any, context: Any):
        super().__init__(role)
        self.settings, self.node_name, self.remote = settings, settings.node, settings.device
        self.timeout_s = float(settings.timeout)
        broker = getattr(context, "broker", None)
        if broker is None:
            raise DeviceError("a driver: node device needs the profile's top-level broker: "
                              "mqtt://HOST:PORT", role=role)
        self.config = broker if isinstance(broker, wire.BrokerConfig) else \
            wire.BrokerConfig.from_settings(broker, getattr(context, "environ", None))
        if self.config.key is None:
            raise DeviceError(f"node {self.node_name} takes only sealed commands, and there "
                              f"is no node key: {wire.KEY_HINT}", role=role)
        self.link: NodeLink | None = None
        self._info: dict[str, Any] = {}

    def connect(self) -> None:
        link = NodeLink.shared(self.config)
        try:
            self._info = link.attach(self.node_name, self.remote, float(self.settings.online))
        except DeviceError as exc:
            link.release()
            raise DeviceNotConnectedError(str(exc), role=self.role) from None
        self.link = link
        super().connect()

    def close(self) -> None:
        if self.link is not None:
            self.link.detach(self.node_name, self.remote)
            self.link.release()
            self.link = None
        super().close()

    def describe(self) -> DeviceInfo:
        node = self.link.node(self.node_name) if self.link else None
        info = self._info
        return DeviceInfo("node", self.role, serial=str(info.get("serial", "")),
                          firmware=str(info.get("firmware", "")),
                          product=str(info.get("product", "")),
                          detail={"node": self.node_name, "device": self.remote,
                                  "node_driver": info.get("driver"), "broker": self.config.url,
                                  "clock_offset_ns": node.offset_ns if node else None,
                                  "rtt_ns": node.rtt_ns if node else None})

    def health(self) -> str | None:
        """None while the node is online; else why not (the engine pauses on it)."""
        return self.link.health(self.node_name) if self.link else None

    def _send(self, op: str, wait_s: float | None = None, **args: Any) -> Any:
        self._require()
        assert self.link is not None
        return self.link.send(self.node_name, self.remote, op, args,
                              timeout_s=wait_s or self.timeout_s)


class NodeSensor(NodeDevice):
    def read(self) -> PmSample | None:
        self._require()
        assert self.link is not None
        sample, self.pending = self.link.take(self.node_name, self.remote)
        return sample

    pending = 0
    """Readings already here behind the one just read (the acquisition reads them at once)."""

    def clean(self) -> None:
        self._send("clean")


class NodeRelay(NodeDevice):
    def __init__(self, role: str, settings: Any, context: Any):
        super().__init__(role, settings, context)
        self._state, self._set_ns, self._boot = False, 0, ""

    @property
    def state(self) -> bool:
        """What we last set, unless the node switched it off since by itself (its safety
        rule) or is another process now (a restarted node starts with its relays off)."""
        if not self._state or self.link is None:
            return False
        off_ns = self.link.relays_off.get((self.node_name, self.remote), 0)
        return off_ns <= self._set_ns and self.link.node(self.node_name).boot == self._boot

    def set(self, on: bool) -> None:
        self._send("set", on=bool(on))
        self._mark(bool(on))

    def pulse(self, seconds: float) -> None:
        self._mark(True)
        try:
            self._send("pulse", wait_s=self.timeout_s + float(seconds), seconds=float(seconds))
        finally:
            self._state = False

    def _mark(self, on: bool) -> None:
        self._state, self._set_ns = on, time.monotonic_ns()
        self._boot = self.link.node(self.node_name).boot if self.link else ""

    def close(self) -> None:
        if self.connected and self.health() is None:
            with contextlib.suppress(DeviceError):
                self.set(False)
        super().close()


class NodeRover(NodeDevice):
    def goto(self, cell: tuple[int, int], heading: str, timeout_s: float | None = None) -> Pose:
        wait = (timeout_s if timeout_s is not None else float(self.settings.goto_timeout))
        answer = self._send("goto", wait_s=wait + self.timeout_s, cell=list(cell),
                            heading=heading, timeout_s=wait)
        return _pose(answer)

    def pose(self) -> Pose:
        return _pose(self._send("pose"))

    def stop(self) -> None:
        self._send("stop")

    def ping(self) -> float:
        began = time.monotonic()
        self._send("ping")
        return time.monotonic() - began


class NodePurifier(NodeDevice):
    def set(self, power: bool, fan: int | None = None, mode: str | None = None) -> None:
        self._send("set", power=bool(power), fan=fan, mode=mode)

    def status(self) -> PurifierStatus:
        return PurifierStatus(**self._send("status"))


class NodeAc(NodeDevice):
    def set(self, power: bool, fan: str | None = None) -> None:
        self._send("set", power=bool(power), fan=fan)


def _pose(answer: dict[str, Any]) -> Pose:
    return Pose(**{**answer, "cell": tuple(answer["cell"])})

