"""What crosses the broker: topic names, message layouts, and the paho client both ends use.

Every message is one JSON object (UTF-8), ``docs/multi-host.md`` lists them. All of them go at
QoS 1 (at least once): a receiver drops what it has seen (readings by ``(boot, seq)``,
answers by command id). Only a node's status is retained, so an engine that subscribes late
still learns who is online; the broker publishes the node's will (``offline``, reason ``lost``)
when the node's connection dies without a goodbye.

Every message a node sends and every command an engine sends is sealed: a ``mac`` field holds
the HMAC-SHA256, under the lab's node key, of the topic and the rest of the message (its
canonical JSON), so a client of the broker without the key can neither command a device nor
pass for a node. A command also names the node's ``boot`` and a ``seq`` that grows with each
command of its sender: a node runs none that is unsealed, sealed for another boot (captured
before a restart), or seen before (a replay). The key comes from a file
(``AEROSAFE_NODE_KEY_FILE``, readable by its owner only) or ``AEROSAFE_NODE_KEY``; it is never
printed, logged or recorded.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import re
import socket
import ssl
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from ..devices.base import DeviceError, DeviceNotConnectedError
from ..protocol.profile import split_broker_url

ROOT = "aerosafe"
QOS = 1
SCHEMA = 1
"""Version of the message layouts, in a node's status: an engine treats a node of another
version as offline (saying so), so nothing is sent to it."""
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
DEFAULT_TLS_PORT = 8883
DEFAULT_KEEPALIVE_S = 2
"""MQTT keepalive: the broker declares a silent client gone after 1.5 times this."""
USERNAME_ENV, PASSWORD_ENV = "AEROSAFE_MQTT_USERNAME", "AEROSAFE_MQTT_PASSWORD"
KEY_ENV, KEY_FILE_ENV = "AEROSAFE_NODE_KEY", "AEROSAFE_NODE_KEY_FILE"
MIN_KEY_CHARS = 32
KEY_HINT = (f"set {KEY_FILE_ENV} to a file holding the lab's node key, the same on the engine's "
            "host and every node's (make one: umask 077; openssl rand -hex 32 > node.key)")
MAC_FIELD = "mac"
SEQ_WINDOW = 64
"""How far behind the newest a sender's command may arrive (QoS 1 may reorder a resend)."""


# ---- topics ---------------------------------------------------------------------------------
def node_topic(node: str, *parts: str) -> str:
    """``aerosafe/node/NAME/...``: ``status``, ``pm/ROLE``, ``cmd``, ``reply/ENGINE``, ``event``."""
    return "/".join((ROOT, "node", node, *parts))


def engine_topic(engine: str) -> str:
    """``aerosafe/engine/ID/status``: an engine's presence (its will says ``offline``)."""
    return f"{ROOT}/engine/{engine}/status"


def split_node_topic(topic: str) -> tuple[str, list[str]] | None:
    """``aerosafe/node/NAME/a/b`` -> ``("NAME", ["a", "b"])``; None for another topic."""
    parts = topic.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[1] != "node":
        return None
    return parts[2], parts[3:]


def check_name(name: str, what: str = "node name") -> str:
    if not NAME_RE.match(name or ""):
        raise DeviceError(f"{what} {name!r}: use letters, digits, '.', '_' or '-' "
                          "(at most 64, no '/', '+' or '#')")
    return name


# ---- messages -------------------------------------------------------------------------------
def encode(message: Mapping[str, Any]) -> bytes:
    return json.dumps(message, separators=(",", ":")).encode()


def decode(payload: bytes) -> dict[str, Any] | None:
    """The JSON object of a payload, or None for anything else (garbage is counted, not fatal)."""
    try:
        message = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    return message if isinstance(message, dict) else None


def canonical(message: Mapping[str, Any]) -> bytes:
    """The bytes a MAC covers: sorted keys, no spaces, ASCII (both ends agree byte for byte)."""
    return json.dumps(message, sort_keys=True, separators=(",", ":")).encode()


def mac_of(key: bytes, topic: str, message: Mapping[str, Any]) -> str:
    """HMAC-SHA256 (hex) of ``topic`` and ``message`` less its ``mac`` field."""
    body = {k: v for k, v in message.items() if k != MAC_FIELD}
    return hmac.new(key, topic.encode() + b"\n" + canonical(body), hashlib.sha256).hexdigest()


def seal(key: bytes, topic: str, message: Mapping[str, Any]) -> bytes:
    """``message`` for ``topic`` as a payload with its MAC."""
    return encode({**message, MAC_FIELD: mac_of(key, topic, message)})


def verified(key: bytes, topic: str, message: Mapping[str, Any]) -> bool:
    """Whether ``message`` (decoded) carries the right MAC for ``topic`` under ``key``."""
    given = message.get(MAC_FIELD)
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(given.encode(), mac_of(key, topic, message).encode())


class SeqWindow:
    """Which sequence numbers of one sender were seen: a replay is refused, a command that QoS 1
    delivered late (less than :data:`SEQ_WINDOW` behind the newest) is not."""

    def __init__(self) -> None:
        self.newest = 0
        self._seen: set[int] = set()

    def fresh(self, seq: int) -> bool:
        """True the first time ``seq`` comes (and it is recent); False for a repeat."""
        if seq <= self.newest - SEQ_WINDOW or seq in self._seen:
            return False
        self._seen.add(seq)
        if seq > self.newest:
            self.newest = seq
            self._seen = {s for s in self._seen if s > seq - SEQ_WINDOW}
        return True


def load_key(environ: Mapping[str, str] | None = None, key_file: str | None = None
             ) -> bytes | None:
    """The lab's node key: from ``key_file``, else the file ``AEROSAFE_NODE_KEY_FILE`` names,
    else ``AEROSAFE_NODE_KEY``; None when none is given. A key file others can read, or a key
    shorter than :data:`MIN_KEY_CHARS`, is a :class:`DeviceError` (the key is never shown)."""
    env = os.environ if environ is None else environ
    path = key_file or env.get(KEY_FILE_ENV)
    if path:
        text = read_secret_file(Path(path).expanduser(), "node key file")
        where = f"node key file {path}"
    elif env.get(KEY_ENV):
        text, where = env[KEY_ENV].strip(), KEY_ENV
    else:
        return None
    if len(text) < MIN_KEY_CHARS:
        raise DeviceError(f"{where}: the key is shorter than {MIN_KEY_CHARS} characters; make "
                          "one with openssl rand -hex 32")
    return text.encode()


def read_secret_file(path: Path, what: str) -> str:
    """The stripped text of a secret file that only its owner may read (DeviceError else)."""
    try:
        mode = path.stat().st_mode
        if mode & 0o077:
            raise DeviceError(f"{what} {path} can be read by other users "
                              f"(mode {mode & 0o777:o}); chmod 600 {path}")
        return path.read_text().strip()
    except OSError as exc:
        raise DeviceError(f"{what} {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise DeviceError(f"{what} {path} is not text") from None


def error_payload(exc: BaseException) -> dict[str, Any]:
    """How a node reports a failed command: the exception's class name and its message."""
    return {"type": type(exc).__name__, "message": str(exc),
            "code": getattr(exc, "code", None), "meaning": getattr(exc, "meaning", "")}


# ---- the broker -----------------------------------------------------------------------------
@dataclass(frozen=True)
class BrokerConfig:
    """Where the broker is and how to log in. Credentials come from the environment."""

    host: str
    port: int
    tls: bool = False
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    ca_certs: str | None = None
    certfile: str | None = None
    keyfile: str | None = None
    tls_insecure: bool = False
    """Accept a certificate whose name does not match (a test rig only)."""
    keepalive_s: int = DEFAULT_KEEPALIVE_S
    key: bytes | None = field(default=None, repr=False, compare=False)
    """The lab's node key (:func:`load_key`); None when none was given."""

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    @classmethod
    def from_url(cls, url: str, *, environ: Mapping[str, str] | None = None,
                 username_env: str = USERNAME_ENV, password_env: str = PASSWORD_ENV,
                 ca_certs: str | None = None, certfile: str | None = None,
                 keyfile: str | None = None, tls_insecure: bool = False,
                 keepalive_s: int = DEFAULT_KEEPALIVE_S,
                 key_file: str | None = None) -> BrokerConfig:
        """``mqtt://HOST[:PORT]`` or ``mqtts://HOST[:PORT]``, credentials and the node key
        from the environment (``protocol.profile.split_broker_url`` says what a URL may be;
        ``key_file`` wins over the environment's key)."""
        try:
            scheme, host, port = split_broker_url(url, username_env, password_env)
        except ValueError as exc:
            raise DeviceError(str(exc)) from None
        env = os.environ if environ is None else environ
        username, password = env.get(username_env) or None, env.get(password_env) or None
        if password and not username:
            raise DeviceError(f"broker {url!r}: {password_env} is set but {username_env} is not")
        tls = scheme == "mqtts" or bool(ca_certs or certfile)
        if tls and scheme == "mqtt" and urlsplit(url).port is None:
            port = DEFAULT_TLS_PORT
        return cls(host, port, tls, username, password, ca_certs, certfile, keyfile,
                   tls_insecure, max(1, int(keepalive_s)), load_key(env, key_file))

    @classmethod
    def from_settings(cls, settings: Any, environ: Mapping[str, str] | None = None,
                      **overrides: Any) -> BrokerConfig:
        """From a profile's ``broker:`` (``BrokerSettings``); ``overrides`` (the node's
        command line) win over its keys where they are not empty."""
        given = {"url": settings.url, "username_env": settings.username_env,
                 "password_env": settings.password_env, "ca_certs": settings.ca_certs,
                 "certfile": settings.certfile, "keyfile": settings.keyfile,
                 "tls_insecure": settings.tls_insecure,
                 "keepalive_s": max(1, round(float(settings.keepalive))),
                 # a profile whose broker names its key file (a later schema) wins over the
                 # environment
                 "key_file": getattr(settings, "key_file", None)}
        given |= {k: v for k, v in overrides.items() if v}
        return cls.from_url(given.pop("url"), environ=environ, **given)


_CONNACK_HINTS = {
    "Bad user name or password": "check {user} and {password} in the environment",
    "Not authorized": "check the user name and password in {user} and {password} (and the "
                      "broker's password file)",
}


def new_client(config: BrokerConfig, client_id: str, *, will_topic: str | None = None,
               will: Mapping[str, Any] | None = None, retain_will: bool = True) -> Any:
    """A paho client for ``config`` (not yet connected), with its will and TLS set."""
    try:
        import paho.mqtt.client as mqtt
    except ImportError:
        raise DeviceError("remote devices need paho-mqtt: pip install 'paho-mqtt>=2.1'"
                          ) from None
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                         protocol=mqtt.MQTTv311, clean_session=True)
    if config.username:
        client.username_pw_set(config.username, config.password)
    if config.tls:
        client.tls_set(ca_certs=config.ca_certs, certfile=config.certfile,
                       keyfile=config.keyfile, cert_reqs=ssl.CERT_REQUIRED)
        if config.tls_insecure:
            client.tls_insecure_set(True)
    if will_topic is not None:
        client.will_set(will_topic, encode(will or {}), qos=QOS, retain=retain_will)
    client.reconnect_delay_set(min_delay=0.2, max_delay=1)  # type: ignore[arg-type]
    return client


def no_delay(client: Any) -> None:
    """Small messages go out at once (Nagle's algorithm would hold a command up to 40 ms
    behind an unacknowledged one); called on each (re)connect, when the socket is new."""
    sock = client.socket()
    with contextlib.suppress(OSError, AttributeError):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def connect(client: Any, config: BrokerConfig, timeout_s: float) -> None:
    """Connect ``client`` and start its network loop; return once the broker accepted it.

    The connection is tried at once, so a refused port or an unknown host is said now; a
    refused login or no answer in ``timeout_s`` stops the client (else paho goes on retrying a
    refused login) and is the one-line :func:`connect_error`. The client's own ``on_connect``
    is called for each accepted connection, reconnects included, after :func:`no_delay`."""
    accepted, refused = threading.Event(), []
    on_connect = client.on_connect

    def accepting(client_, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:  # the first time, said below; later, paho tries again
            refused.append(str(reason_code))
            accepted.set()
            return
        no_delay(client_)
        if on_connect is not None:
            on_connect(client_, userdata, flags, reason_code, properties)
        accepted.set()

    client.on_connect = accepting
    try:
        client.connect(config.host, config.port, keepalive=config.keepalive_s)
    except (OSError, ValueError) as exc:
        raise connect_error(config, exc) from None
    client.loop_start()
    if not accepted.wait(timeout_s) or refused:
        client.disconnect()
        client.loop_stop()
        raise connect_error(config, refused[0] if refused else
                            f"no connection within {timeout_s:g} s")


def connect_error(config: BrokerConfig, reason: Any) -> DeviceNotConnectedError:
    """The one-line error of a refused or failed connection to the broker."""
    text = reason.strerror if isinstance(reason, OSError) and reason.strerror else str(reason)
    hint = _CONNACK_HINTS.get(text, "is the broker running there, and reachable from here?")
    hint = hint.format(user=USERNAME_ENV, password=PASSWORD_ENV)
    return DeviceNotConnectedError(f"MQTT broker {config.url}: {text}; {hint}")
