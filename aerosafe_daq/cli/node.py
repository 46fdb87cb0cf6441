"""``aerosafe node``: serve this host's devices to an engine elsewhere (docs/multi-host.md)."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path

import typer

from .common import ArgumentError, examples_epilog, parse_duration, reporting


def register(root: typer.Typer) -> None:
    root.command("node", epilog=examples_epilog(
        "aerosafe node --profile pi-sensors.yaml --broker mqtt://192.168.1.10:1883 "
        "--name pi-sensors",
        "aerosafe node --profile pi-cougher.yaml --grace '10 s'"))(node)


def node(
    profile: Path = typer.Option(..., help="Device profile of this host's devices (any drivers, "
                                 "real or sim; roles named as the engine's profile refers to "
                                 "them)."),
    broker: str = typer.Option("", help="mqtt://HOST:PORT (mqtts:// for TLS); default: the "
                               "profile's broker. User and password come from "
                               "AEROSAFE_MQTT_USERNAME / AEROSAFE_MQTT_PASSWORD."),
    name: str = typer.Option("", help="The node's name on the broker (default: the profile's "
                             "name)."),
    testbed: Path | None = typer.Option(None, help="Testbed file, for sim devices and to "
                                        "expand sensors \"*\"."),
    grace: str = typer.Option("5 s", help="How long without the broker before this node "
                              "switches its relays off by itself: a duration."),
    seed: int = typer.Option(0, help="Seed of the simulated testbed (sim devices)."),
    ca_certs: str = typer.Option("", help="TLS: CA bundle that signed the broker's "
                                 "certificate."),
    certfile: str = typer.Option("", help="TLS: this node's client certificate."),
    keyfile: str = typer.Option("", help="TLS: the key of --certfile."),
    tls_insecure: bool = typer.Option(False, help="TLS: accept a certificate for another host "
                                      "name (test rigs only)."),
    key_file: str = typer.Option("", help="File of the lab's node key (mode 600), the same as "
                                 "the engine's; default: the file AEROSAFE_NODE_KEY_FILE "
                                 "names (or the key in AEROSAFE_NODE_KEY)."),
) -> None:
    """Open this host's devices and serve them through the broker until Ctrl-C or SIGTERM;
    relays off then, and whenever the broker is gone for --grace. Only commands sealed with
    the lab's node key run."""
    with reporting():
        from ..devices.registry import context_for, open_device, profile_roles
        from ..protocol import load_profile, load_testbed
        from ..remote.node import NodeServer
        from ..remote.wire import KEY_HINT, BrokerConfig

        grace_s = parse_duration(grace, "--grace")
        if not 0 < grace_s <= 600:
            raise ArgumentError(f"--grace {grace_s:g} s: use more than 0 and at most 600 s")
        bed = load_testbed(testbed) if testbed is not None else None
        prof = load_profile(profile, bed)
        remote = [role for role, entry in profile_roles(prof) if entry.driver == "node"]
        if remote:
            verb = "is" if len(remote) == 1 else "are"
            raise ArgumentError(f"{profile}: {', '.join(remote)} {verb} itself on a node; a "
                                "node serves its own devices")
        tls = {"ca_certs": ca_certs, "certfile": certfile, "keyfile": keyfile,
               "tls_insecure": tls_insecure, "key_file": key_file}
        if prof.broker is not None:
            config = BrokerConfig.from_settings(prof.broker, url=broker, **tls)
        elif broker:
            config = BrokerConfig.from_url(broker, **{k: v or None for k, v in tls.items()})
        else:
            raise ArgumentError("give --broker mqtt://HOST:PORT (or a broker: in the profile)")
        if config.key is None:
            raise ArgumentError(f"no node key, so no engine could command this node: "
                                f"{KEY_HINT}, or give --key-file")
        roles = profile_roles(prof, [s.id for s in bed.sensors] if bed else None)
        if any(role == "sensors.*" for role, _ in roles):
            raise ArgumentError(f"{profile}: sensors \"*\" needs --testbed to say which "
                                "sensors there are")
        if not roles:
            raise ArgumentError(f"{profile}: the profile names no device")
        context = context_for(prof, bed, seed, real_time=True)
        limits = {role.partition(".")[2]: float(getattr(entry, "silent_limit", 10.0))
                  for role, entry in roles if role.startswith("sensors.")}
        with contextlib.ExitStack() as stack:
            opened = {role: stack.enter_context(open_device(role, entry, context))
                      for role, entry in roles}
            server = NodeServer(name or prof.name, opened, config, grace_s=grace_s,
                                clock=context.clock, silent_limits=limits,
                                log=lambda line: print(line, flush=True))
            server.start()
            stack.callback(server.close)
            listing = ", ".join(f"{r} ({e.driver})" for r, e in roles)
            print(f"node {server.name}: online at {config.url}, {len(opened)} device"
                  f"{'s' if len(opened) != 1 else ''}: {listing}; Ctrl-C stops", flush=True)
            _serve(server)
        print(f"node {name or prof.name}: stopped, relays off", flush=True)


def _serve(server) -> None:
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
