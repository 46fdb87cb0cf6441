"""A real Mosquitto broker on loopback, for the tests of the MQTT device nodes.

:class:`Broker` writes a config into a folder it is given and runs ``mosquitto -c`` on it as a
child process, listening on 127.0.0.1 only, on a free port picked once and kept for the
broker's life (so :meth:`Broker.restart` comes back where clients left it). Nothing persists
between starts. Everything mosquitto has to say goes to files in that folder:
``mosquitto.log`` (its log, every type) and ``mosquitto.out`` (stdout and stderr, where a
config error shows before the log opens); :meth:`Broker.log_tail` reads them back, and a
failed :meth:`Broker.start` quotes them.

Options:

- ``users={"node": "secret", ...}``: a password file (``mosquitto_passwd``) and no anonymous
  clients; a wrong password gets CONNACK "not authorized";
- ``acl=LAB_ACL``: an ACL file, here the one docs/multi-host.md gives a lab (the engine may
  command every node; a node, whose user name is its ``--name``, may only say things on its
  own topics and hear its own commands); :func:`lab_broker` is a broker set up so, with a user
  for the engine and for each node name the tests use, and :meth:`Broker.login` the
  environment (user, password, node key) a process of that user needs;
- ``tls=True``: a throwaway CA and a server certificate for 127.0.0.1 and localhost, made
  with the ``openssl`` CLI; the one listener speaks TLS only and :attr:`Broker.ca_path` is
  what a client trusts (paho: ``client.tls_set(ca_certs=broker.ca_path)``).

::

    with Broker(tmp_path / "broker", users={"node": "pw"}) as broker:
        client.username_pw_set("node", "pw")
        client.connect(broker.host, broker.port)
        broker.kill()       # the broker disappears: SIGKILL, no goodbye to clients
        broker.start()      # back on the same port

Tests get one started from the ``broker`` fixture in ``tests/conftest.py``, which skips where
the Debian package mosquitto is not installed (CI installs it).

When the tests run as root, the config says ``user root``: mosquitto would otherwise drop to
the ``mosquitto`` user, which cannot read pytest's private tmp folders.

Around the broker, what the multi-host test and ``benchmarks/bench_remote.py`` share:
:class:`NodeProcess` (``aerosafe node`` as a child process, back once it is online) and
:func:`write_yaml` (a profile or testbed written from a dict).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

HOST = "127.0.0.1"
START_TIMEOUT_S = 10.0
STOP_TIMEOUT_S = 5.0
ENGINE_USER = "engine"
NODE_KEY = "5e1f" * 16
"""The lab's node key in the tests (64 hex digits, as ``openssl rand -hex 32`` makes)."""
LAB_NODES = ("bench", "other", "pi-relays", "pi-rover", "pi-sensors", "pi-cougher")
LAB_ACL = """\
# the engine: commands to every node, everything the nodes say, its own presence
user engine
topic write aerosafe/node/+/cmd
topic read aerosafe/node/+/status
topic read aerosafe/node/+/pm/#
topic read aerosafe/node/+/event
topic read aerosafe/node/+/reply/#
topic readwrite aerosafe/engine/+/status

# every node, its user name its --name: its own topics only, and the engines' presence
pattern readwrite aerosafe/node/%u/status
pattern write aerosafe/node/%u/pm/#
pattern write aerosafe/node/%u/event
pattern readwrite aerosafe/node/%u/reply/#
pattern readwrite aerosafe/node/%u/cmd
pattern read aerosafe/engine/+/status
"""


def mosquitto_path() -> str | None:
    """The broker's executable, or None where the Debian package mosquitto is not installed."""
    if os.access("/usr/sbin/mosquitto", os.X_OK):
        return "/usr/sbin/mosquitto"
    return shutil.which("mosquitto")


def port_is_free(port: int) -> bool:
    """Whether a listener could bind ``port`` now (as mosquitto does, with SO_REUSEADDR)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((HOST, port))
        except OSError:
            return False
        return True


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


class Broker:
    """One mosquitto process on ``127.0.0.1:<port>``, its files in ``folder``."""

    def __init__(self, folder: Path, *, users: dict[str, str] | None = None,
                 tls: bool = False, acl: str | None = None):
        executable = mosquitto_path()
        if executable is None:
            raise FileNotFoundError("mosquitto is not installed (Debian package mosquitto)")
        self.executable = executable
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.users = dict(users) if users is not None else None
        self.tls = tls
        self.acl = acl
        self.acl_path = self.folder / "acl" if acl is not None else None
        self.port = free_port()
        self.config_path = self.folder / "mosquitto.conf"
        self.log_path = self.folder / "mosquitto.log"
        self.output_path = self.folder / "mosquitto.out"
        self.password_path = self.folder / "passwd" if users is not None else None
        self.ca_path: Path | None = None
        self._process: subprocess.Popen | None = None
        self._write_config()

    # --- what clients need -------------------------------------------------------------------

    @property
    def host(self) -> str:
        return HOST

    @property
    def url(self) -> str:
        return f"{'mqtts' if self.tls else 'mqtt'}://{HOST}:{self.port}"

    def login(self, user: str, *, key: str | None = NODE_KEY) -> dict[str, str]:
        """The environment of a process that logs in as ``user`` (and holds the node key)."""
        from aerosafe_daq.remote import wire

        env = {wire.USERNAME_ENV: user, wire.PASSWORD_ENV: (self.users or {})[user]}
        return env | ({wire.KEY_ENV: key} if key else {})

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.poll() is None

    # --- life ----------------------------------------------------------------------------------

    def start(self) -> Broker:
        """Run mosquitto and wait until its port takes TCP connections."""
        if self.running:
            return self
        if not port_is_free(self.port):  # else the probe below would find the other listener
            raise RuntimeError(f"{HOST}:{self.port} is taken by another process")
        with self.output_path.open("ab") as output:
            self._process = subprocess.Popen(
                [self.executable, "-c", str(self.config_path)],
                stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            code = self._process.poll()
            if code is not None:
                self._process = None
                raise RuntimeError(f"mosquitto exited with {code} on start; its log ends:\n"
                                   f"{self.log_tail()}")
            with contextlib.suppress(OSError), \
                    socket.create_connection((HOST, self.port), timeout=0.2):
                return self
            if time.monotonic() > deadline:
                self.kill()
                raise RuntimeError(f"mosquitto not listening on {HOST}:{self.port} after "
                                   f"{START_TIMEOUT_S:.0f} s; its log ends:\n{self.log_tail()}")
            time.sleep(0.02)

    def stop(self) -> None:
        """SIGTERM (mosquitto closes its clients' connections), then SIGKILL if it lingers."""
        if self._process is None:
            return
        if self._process.poll() is None:
            self._process.send_signal(signal.SIGTERM)
            try:
                self._process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        self._process = None

    def kill(self) -> None:
        """SIGKILL: the broker disappears without a word to its clients."""
        if self._process is None:
            return
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait()
        self._process = None

    def restart(self) -> Broker:
        """Stop, then start again on the same port (mosquitto binds with SO_REUSEADDR)."""
        self.stop()
        return self.start()

    def __enter__(self) -> Broker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def log_tail(self, lines: int = 30) -> str:
        """The last lines of mosquitto's output and log, for failure messages."""
        parts = []
        for path in (self.output_path, self.log_path):
            if path.exists():
                text = path.read_text(errors="replace").splitlines()[-lines:]
                if text:
                    parts.append(f"--- {path.name}\n" + "\n".join(text))
        return "\n".join(parts) or "(mosquitto wrote nothing)"

    # --- files ---------------------------------------------------------------------------------

    def _write_config(self) -> None:
        lines = [
            f"listener {self.port} {HOST}",
            "persistence false",
            # small messages out at once, as docs/multi-host.md asks of a lab's broker: with
            # Nagle's algorithm a command's answer waits about 40 ms on loopback
            "set_tcp_nodelay true",
            f"log_dest file {self.log_path}",
            "log_type all",
            "log_timestamp true",
            "connection_messages true",
        ]
        if os.geteuid() == 0:
            lines.append("user root")
        if self.users is None:
            lines.append("allow_anonymous true")
        else:
            self._write_passwords()
            lines += ["allow_anonymous false", f"password_file {self.password_path}"]
        if self.acl is not None:
            assert self.acl_path is not None
            self.acl_path.write_text(self.acl)
            self.acl_path.chmod(0o600)
            lines.append(f"acl_file {self.acl_path}")
        if self.tls:
            ca, cert, key = self._write_certificates()
            self.ca_path = ca
            lines += [f"cafile {ca}", f"certfile {cert}", f"keyfile {key}"]
        self.config_path.write_text("\n".join(lines) + "\n")

    def _write_passwords(self) -> None:
        assert self.password_path is not None and self.users is not None
        self.password_path.unlink(missing_ok=True)
        tool = shutil.which("mosquitto_passwd")  # in the Debian package with the broker
        for user, password in self.users.items():
            create = [] if self.password_path.exists() else ["-c"]
            subprocess.run([tool or "mosquitto_passwd", "-b", *create, str(self.password_path),
                            user, password], check=True, capture_output=True)
        self.password_path.chmod(0o600)

    def _write_certificates(self) -> tuple[Path, Path, Path]:
        """A CA and a server certificate it signs, for 127.0.0.1 and localhost; valid 2 days."""
        tls = self.folder / "tls"
        tls.mkdir(exist_ok=True)
        ca, ca_key = tls / "ca.crt", tls / "ca.key"
        cert, key, request = tls / "server.crt", tls / "server.key", tls / "server.csr"
        extensions = tls / "server.ext"
        extensions.write_text(
            "basicConstraints = critical, CA:FALSE\n"
            "keyUsage = critical, digitalSignature, keyEncipherment\n"
            "extendedKeyUsage = serverAuth\n"
            "subjectAltName = IP:127.0.0.1, DNS:localhost\n"
            "subjectKeyIdentifier = hash\n"
            "authorityKeyIdentifier = keyid, issuer\n")
        new_key = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
        openssl(["req", "-x509", *new_key, "-keyout", ca_key, "-out", ca, "-days", "2",
                 "-subj", "/CN=aerosafe test CA",
                 "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign"])
        openssl(["req", "-new", *new_key, "-keyout", key, "-out", request,
                 "-subj", "/CN=localhost"])
        openssl(["x509", "-req", "-in", request, "-CA", ca, "-CAkey", ca_key,
                 "-CAcreateserial", "-out", cert, "-days", "2", "-extfile", extensions])
        return ca, cert, key


def lab_broker(folder: Path, nodes: tuple[str, ...] = LAB_NODES, **options) -> Broker:
    """A broker (not started) as a lab's: no anonymous clients, :data:`LAB_ACL`, a user for the
    engine and one for each of ``nodes`` (its password its name backwards)."""
    users = {ENGINE_USER: "engine-secret", **{name: name[::-1] + "-pw" for name in nodes}}
    return Broker(folder, users=users, acl=LAB_ACL, **options)


def openssl(args: list) -> None:
    done = subprocess.run(["openssl", *map(str, args)], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed:\n{done.stderr}")


# ---- around the broker -------------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[1]


def write_yaml(path: Path, data: dict) -> Path:
    """``data`` as a YAML file at ``path`` (a device profile, a testbed); the path."""
    from ruamel.yaml import YAML

    writer = YAML(typ="safe", pure=True)
    writer.default_flow_style = False
    with Path(path).open("w") as out:
        writer.dump(data, out)
    return Path(path)


class NodeProcess:
    """``aerosafe node --profile PROFILE --broker URL --name NAME [ARGS]`` as a child process.

    :meth:`start` returns once the node printed that it is online (else it raises with what
    the node printed); :meth:`stop` is SIGTERM (relays off, ``offline`` said), :meth:`kill`
    SIGKILL (the broker publishes its will). ``lines`` is everything it printed."""

    def __init__(self, name: str, profile: Path, broker_url: str, *args: str,
                 light: bool = False, env: dict[str, str] | None = None):
        self.name = name
        self.env = {**os.environ, **(env or {})}
        """Its environment: ours, with ``env`` over it (its broker login, the node key)."""
        # light: as the node install runs it, with pandas, scipy & co. absent (light_node.py)
        runner = [str(Path(__file__).with_name("light_node.py"))] if light else [
            "-m", "aerosafe_daq"]
        self.command = [sys.executable, *runner, "node", "--profile",
                        str(profile), "--broker", broker_url, "--name", name, *args]
        self.proc: subprocess.Popen | None = None
        self.lines: list[str] = []

    def start(self, timeout_s: float = 60.0) -> NodeProcess:
        self.proc = subprocess.Popen(self.command, cwd=REPO, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=self.env)
        online = threading.Event()
        threading.Thread(target=self._read, args=(self.proc, online), daemon=True).start()
        if not online.wait(timeout_s):
            self.kill()
            raise RuntimeError(f"aerosafe node {self.name} not online:\n" + "".join(self.lines))
        return self

    def _read(self, proc: subprocess.Popen, online: threading.Event) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line)
            if "online at" in line:
                online.set()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def said(self, text: str) -> bool:
        return any(text in line for line in self.lines)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.kill()

    def __enter__(self) -> NodeProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
