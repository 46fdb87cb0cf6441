"""Facts about the purifier models the toolkit knows, so a profile can name one by model.

Clean-air delivery rates are the makers' rated figures at the top fan level; lower levels are
scaled by the fan's share of the top airflow (the makers publish only the top figure), and a
profile can override any level with ``cadr:``.
"""

from __future__ import annotations

from dataclasses import dataclass

M3_PER_H = 1 / 3600  # m3/s per m3/h


@dataclass(frozen=True)
class PurifierModel:
    name: str
    cadr_m3_per_s: dict[int, float]
    """Clean-air delivery rate at each fan level."""
    modes: tuple[str, ...]

    @property
    def levels(self) -> tuple[int, ...]:
        return tuple(self.cadr_m3_per_s)


def _levels(rated_m3_per_h: float, shares: tuple[float, ...]) -> dict[int, float]:
    return {i + 1: rated_m3_per_h * share * M3_PER_H for i, share in enumerate(shares)}


PURIFIERS: dict[str, PurifierModel] = {
    # Levoit Core 200S: 3 fan levels, modes manual and sleep (no auto), about 167 m3/h rated.
    "core-200s": PurifierModel("core-200s", _levels(167.0, (0.40, 0.70, 1.0)), ("manual", "sleep")),
    "core-300s": PurifierModel("core-300s", _levels(214.0, (0.40, 0.70, 1.0)),
                               ("manual", "sleep", "auto")),
    # Core 400S: 4 levels, 442 m3/h (260 cfm) rated.
    "core-400s": PurifierModel("core-400s", _levels(442.0, (0.30, 0.55, 0.80, 1.0)),
                               ("manual", "sleep", "auto")),
}
