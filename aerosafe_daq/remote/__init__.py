"""A lab across several hosts: devices served by ``aerosafe node`` through an MQTT broker.

:mod:`.wire` is what crosses the broker (topics, messages, the paho client of both ends),
:mod:`.node` the node that serves a host's devices, :mod:`.client` the engine's side: the
``driver: node`` devices, the same interfaces as local ones. ``docs/multi-host.md`` says how
to set a lab up and lists every topic and message.
"""
