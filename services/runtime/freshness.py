"""How old is a message, and can that age be trusted? One rule for every consumer of stamped input.

A stamp further ahead of our clock than ``max_skew_s`` (a negative age) is a clock step or skew between
boxes, not a fresh message: its age says nothing about freshness, so it is refused too. NTP keeps boxes
within a few ms; PTP within microseconds.
"""

from __future__ import annotations


def age_verdict(age_s: float, max_age_s: float, max_skew_s: float) -> str | None:
    """None when ``age_s`` (our clock minus the sender's stamp) is fresh, else ``stale`` (older than
    ``max_age_s``) or ``clock_skew`` (from more than ``max_skew_s`` in the future)."""
    if age_s > max_age_s:
        return "stale"
    if age_s < -max_skew_s:
        return "clock_skew"
    return None
