"""Log lines about bad input that a flood of bad input cannot multiply.

A process never dies of a bad message, a bad reading or a stranger's
token: it drops the input with one clear log line and goes on. Bad input
can come thousands of times a second (a hostile process, a broken peer), so
:class:`RateLimitedLog` logs the first of each reason at once and, within
``every_s`` of that line, only counts the others; the next line of that
reason says how many were held back. Shared by the robot shell, the world
shell, the robots' lock-step client and the supervisor's monitor.
"""

from __future__ import annotations

import logging
from time import monotonic

#: Most reasons one log keeps a time for (reasons are fixed texts, so this is never reached in practice).
MAX_REASONS = 256


class RateLimitedLog:
    """At most one line per ``reason`` every ``every_s`` seconds on ``logger``, with a count of those held back.

    ``reason`` is a short fixed text the caller chooses (never taken from
    the input), so the reasons stay few; the line itself may say anything.
    """

    def __init__(self, logger: logging.Logger, every_s: float = 10.0, level: int = logging.WARNING) -> None:
        self.logger, self.every_s, self.level = logger, every_s, level
        self._last: dict[str, float] = {}  # reason -> when its last line was logged (monotonic) [s]
        self.held: dict[str, int] = {}  # reason -> lines held back since its last line
        self.counts: dict[str, int] = {}  # reason -> every call, logged or not

    def __call__(self, reason: str, msg: str, *args, exc_info=None) -> bool:
        """Log ``msg % args`` unless a line of ``reason`` went out less than ``every_s`` ago; True if logged."""
        if len(self.counts) >= MAX_REASONS and reason not in self.counts:
            self.counts.clear()
        self.counts[reason] = self.counts.get(reason, 0) + 1
        now = monotonic()
        last = self._last.get(reason)
        if last is not None and now - last < self.every_s:
            self.held[reason] = self.held.get(reason, 0) + 1
            return False
        if len(self._last) >= MAX_REASONS and reason not in self._last:
            self._last.clear()
            self.held.clear()
        self._last[reason] = now
        held = self.held.pop(reason, 0)
        if held:
            msg += f" (and {held} more of these since the last such line)"
        self.logger.log(self.level, msg, *args, exc_info=exc_info)
        return True
