"""The progress actor of the Ray backend, in a module that imports nothing so that its worker starts at once."""


class ProgressLog:
    """Collects what shard workers report (an attempt's start, with its pid, and every episode done)."""

    def __init__(self):
        self._events: list[dict] = []

    def report(self, event: dict) -> None:
        self._events.append(event)

    def drain(self) -> list[dict]:
        events, self._events = self._events, []
        return events
