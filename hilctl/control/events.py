"""Where the loop's events go (activated, done, safe_stop, can_fault, internal_error): to
``on_event`` when the caller gives one (the daemon's structured log), else internal errors
to stdlib logging, so that a traceback is never lost; and to the run's observer. A failing
sink never takes the loop's safe state with it."""

from __future__ import annotations

import logging
import traceback
from collections.abc import Callable

_log = logging.getLogger("hilctl.control.loop")

EventSink = Callable[[str, dict[str, object]], None]


class Events:
    """``sink``: the caller's (a log); ``observer``: the run's observer's, which sees every
    event too (:mod:`hilctl.control.observer`)."""

    def __init__(self, sink: EventSink | None = None, observer: EventSink | None = None) -> None:
        self.sink = sink
        self.observer = observer
        self._frames_out_of_order = False

    def emit(self, name: str, fields: dict[str, object]) -> None:
        for sink in (self.sink, self.observer):
            if sink is None:
                continue
            try:
                sink(name, fields)
            except Exception:
                _log.exception("event sink failed on %s", name)

    def frame_fault(self, detail: str) -> None:
        """An FBG frame out of order (its sequence or its timestamp): said once a burst."""
        if not self._frames_out_of_order:
            self.emit("fbg_fault", {"kind": "order", "detail": detail})
        self._frames_out_of_order = True

    def frame_in_order(self) -> None:
        """A frame in order again: the burst is over."""
        self._frames_out_of_order = False

    def can_fault(self, kind: str, text: str) -> None:
        """The codec's report of a frame it refused (bad CRC, counter, range...)."""
        self.emit("can_fault", {"kind": kind, "detail": text})

    def internal_error(self, part: str, reason: str, err: BaseException) -> None:
        """An unexpected exception in ``part`` of the loop, with its traceback."""
        text = "".join(traceback.format_exception(err))
        if self.sink is None:
            _log.error("%s in %s\n%s", reason, part, text)
        self.emit("internal_error", {"part": part, "error": reason, "traceback": text})
