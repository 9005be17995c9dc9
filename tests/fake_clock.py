"""A fake CLOCK_MONOTONIC for tests that drive a node's handlers: time moves only when a test
moves it (`clock.ns += ...`), so what they assert never depends on this host's timing."""

from types import ModuleType


class FakeClock:
    def __init__(self, ns: int = 10**12):
        self.ns = ns

    def monotonic_ns(self) -> int:
        return self.ns


def install(monkeypatch, module: ModuleType) -> FakeClock:
    """A FakeClock behind `module.time.monotonic_ns` (e.g. a role's node module) for one test."""
    clock = FakeClock()
    monkeypatch.setattr(module.time, "monotonic_ns", clock.monotonic_ns)
    return clock
