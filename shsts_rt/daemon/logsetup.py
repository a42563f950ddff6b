"""structlog set-up: JSON lines under systemd (``$JOURNAL_STREAM`` or ``$INVOCATION_ID`` set), a readable
console renderer otherwise. Logs go to stderr; the per-tick line of ``run --emulator`` goes to stdout."""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


class _StderrLogger:
    """Writes each rendered line to whatever ``sys.stderr`` is *now* (not the object at configure time)."""

    def __init__(self, *args: object) -> None:
        pass

    def msg(self, message: str) -> None:
        # stderr closed (shutdown, a detached terminal): logs are best effort
        with contextlib.suppress(ValueError, OSError):
            print(message, file=sys.stderr, flush=True)

    log = debug = info = warning = warn = error = critical = exception = fatal = msg


def under_systemd() -> bool:
    return bool(os.environ.get("JOURNAL_STREAM") or os.environ.get("INVOCATION_ID"))


def configure(fmt: str = "auto", level: str = "info") -> None:
    use_json = fmt == "json" or (fmt == "auto" and under_systemd())
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer()
        if use_json
        else structlog.dev.ConsoleRenderer(colors=sys.stderr.isatty())
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, logging.INFO)),
        logger_factory=_StderrLogger,
        cache_logger_on_first_use=False,
    )


def get_logger(name: str = "shsts-rt") -> structlog.typing.FilteringBoundLogger:
    """The daemon's logger; configures the default (stderr, auto format) if nobody has yet, so log lines
    never mix into stdout (the per-tick lines and ``status --json`` live there)."""
    if not structlog.is_configured():
        configure()
    return structlog.get_logger(name)


class LevelMethods:
    """debug / info / warning / error as ``self._emit(level, event, **fields)``: the one place the four
    level methods are spelt out for the project's own loggers (Deduplicator, hil.soak.SoakLog)."""

    def _emit(self, level: str, event: str, **kw: Any) -> None:
        raise NotImplementedError

    def debug(self, event: str, **kw: Any) -> None:
        self._emit("debug", event, **kw)

    def info(self, event: str, **kw: Any) -> None:
        self._emit("info", event, **kw)

    def warning(self, event: str, **kw: Any) -> None:
        self._emit("warning", event, **kw)

    def error(self, event: str, **kw: Any) -> None:
        self._emit("error", event, **kw)


class RecordingLog:
    """A stand-in for the daemon's structlog logger that keeps its state transitions in ``events``
    (dicts: tick, level, event, fields) instead of printing them: used by the HIL runner (events go into
    metrics.json; a run's console shows the progress line only) and by the timing benchmark (keeps the
    console quiet). ``tick`` returns the current tick number for entries that do not carry one."""

    def __init__(self, tick: Callable[[], int] | None = None) -> None:
        self.events: list[dict[str, Any]] = []
        self._k = tick or (lambda: 0)

    def _add(self, level: str, event: str, **kw: Any) -> None:
        entry = {"tick": kw.pop("tick", self._k()), "level": level, "event": event}
        entry.update(
            {k: v if isinstance(v, int | float | str | bool) or v is None else str(v) for k, v in kw.items()}
        )
        self.events.append(entry)

    def debug(self, event: str, **kw: Any) -> None:
        pass

    def info(self, event: str, **kw: Any) -> None:
        self._add("info", event, **kw)

    def warning(self, event: str, **kw: Any) -> None:
        self._add("warning", event, **kw)

    def error(self, event: str, **kw: Any) -> None:
        self._add("error", event, **kw)

    def bind(self, **kw: Any) -> RecordingLog:
        return self


class Deduplicator(LevelMethods):
    """Wraps the daemon's logger: a message that repeats (every tick, or flapping raised / cleared) is
    logged the first time and on every change, then held back; once ``window_s`` has passed since it was
    last written, the next occurrence (or :meth:`flush`, called every tick) writes one
    ``"<event> (repeated N times in 60 s)"`` line with the count instead of N lines.

    A message is the same when its level, event and fields match, ignoring the fields in ``VOLATILE``
    (tick numbers, counters, timings). ``EXEMPT`` events (state changes, operator resumes) always pass.
    ``now``: the loop's time in seconds (loop time, so lockstep runs and tests are deterministic)."""

    VOLATILE = frozenset(
        {
            "tick",
            "k",
            "late_s",
            "skipped",
            "reconnects",
            "trips",
            "lockouts",
            "resumes",
            "auto_recoveries",
            "refused_total",
            "times",
            "old",
            "new",
            "requested",
        }
    )
    EXEMPT = frozenset({"state change", "resume requested", "daemon started", "stopped"})

    def __init__(self, log: Any, now: Callable[[], float], window_s: float = 60.0) -> None:
        self.inner = log
        self.now = now
        self.window_s = window_s
        # key -> [time last written, suppressed count, level, event, fields of the last occurrence]
        self._seen: dict[tuple[Any, ...], list[Any]] = {}
        self.suppressed = 0

    def _key(self, level: str, event: str, kw: dict[str, Any]) -> tuple[Any, ...]:
        return (level, event, tuple(sorted((k, repr(v)) for k, v in kw.items() if k not in self.VOLATILE)))

    def _emit(self, level: str, event: str, **kw: Any) -> None:
        if event in self.EXEMPT:
            getattr(self.inner, level)(event, **kw)
            return
        key = self._key(level, event, kw)
        t = self.now()
        entry = self._seen.get(key)
        if entry is None:
            if len(self._seen) > 1000:  # bounded memory: forget the oldest
                self._seen.pop(next(iter(self._seen)))
            self._seen[key] = [t, 0, level, event, kw]
            getattr(self.inner, level)(event, **kw)
            return
        if t - entry[0] < self.window_s:
            entry[1] += 1
            entry[4] = kw
            self.suppressed += 1
            return
        self._summary(entry, t)
        entry[0], entry[1], entry[4] = t, 0, kw
        getattr(self.inner, level)(event, **kw)

    def _summary(self, entry: list[Any], t: float) -> None:
        if entry[1]:
            getattr(self.inner, entry[2])(
                f"{entry[3]} (repeated {entry[1]} times in {self.window_s:g} s)",
                repeated=entry[1],
                **entry[4],
            )

    def flush(self) -> None:
        """Write the summaries whose window has passed (called once per tick)."""
        t = self.now()
        for key, entry in list(self._seen.items()):
            if t - entry[0] >= self.window_s:
                self._summary(entry, t)
                del self._seen[key]

    def __getattr__(self, name: str) -> Any:  # bind(), named(), events ... of the wrapped logger
        return getattr(self.inner, name)
