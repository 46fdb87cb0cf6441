"""Byte-level emulators of the real hardware, for tests and for bringing up a lab without it.

Each speaks the real device's wire protocol over a real byte stream (a pseudo-terminal, TCP,
HTTP, an ALSA device), so the real drivers are tested end to end, faults included.
"""
