"""The light-delay presets of the rover -> ground link, shared by the space_link and the ground station."""
from __future__ import annotations

DELAY_PRESETS_S = {"moon": 1.3, "mars-min": 3 * 60.0, "mars-max": 22 * 60.0}


def parse_delay(text: str) -> float:
    """`moon`, `mars-min`, `mars-max` or a number of seconds."""
    if text in DELAY_PRESETS_S:
        return DELAY_PRESETS_S[text]
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"delay must be one of {sorted(DELAY_PRESETS_S)} or seconds, not {text!r}") from None
    if value < 0:
        raise ValueError("delay must be >= 0")
    return value
