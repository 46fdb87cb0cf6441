"""Faults an emulator can be told to inject, by name."""

from __future__ import annotations


class Faults(dict[str, int | None]):
    """Armed faults: ``faults[name] = n`` for the next ``n`` answers, ``None`` until cleared."""

    def take(self, fault: str) -> bool:
        """Whether ``fault`` applies to this answer; uses up one of its count."""
        if fault not in self:
            return False
        left = self[fault]
        if left is not None:
            if left <= 1:
                del self[fault]
            else:
                self[fault] = left - 1
        return True
