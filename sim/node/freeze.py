"""Noticing that this process did not run: frozen (SIGSTOP), or starved of the CPU.

A frozen simulator cannot tell from its robots' tokens alone whether they died: its own
router stopped answering them, so their links ran out during its freeze, and their
tokens vanish and come back once it runs again. What it can tell is that it did not
run: a thread of its own that sleeps ``tick`` [s] at a time wakes up late by the length
of the freeze. ``FreezeWatch`` is that thread; the simulator asks it, between events,
for the longest gap since it last asked (docs/reliability.md, "Outages").
"""

from __future__ import annotations

import threading
import time

TICK = 0.05  # [s] how often the watch wakes up


class FreezeWatch:
    """A thread that wakes up every ``tick`` [s] and keeps the longest time [s] it
    overslept by since ``take`` was last called."""

    def __init__(self, tick: float = TICK) -> None:
        self.tick = tick
        self._longest = 0.0  # [s] since the last take
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="freeze-watch", daemon=True)

    def start(self) -> FreezeWatch:
        self._thread.start()
        return self

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.tick):
            now = time.monotonic()
            late = now - last - self.tick  # [s] the oversleep: the process did not run
            if late > 0.0:
                with self._lock:
                    self._longest = max(self._longest, late)
            last = now

    def take(self) -> float:
        """The longest oversleep [s] since the last call (0 if the process always ran)."""
        with self._lock:
            longest, self._longest = self._longest, 0.0
        return longest

    def stop(self) -> None:
        """End the thread (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)


class Outage:
    """The time after the simulator's own freeze during which its robots stay in the
    world without their tokens: until every robot that was in the world has its token
    (again), and at least one lease after the freeze (by then each link that ran out
    during it has said so); at most ``grace`` [s] after the freeze: a robot not back by
    then is gone."""

    def __init__(self, robots: set[int], now: float, lease: float, grace: float) -> None:
        self.robots = robots  # [ids] in the world when the simulator froze
        self.settled = now + lease  # [s] monotonic
        self.until = now + grace  # [s] monotonic

    def over(self, alive: set[int], now: float) -> bool:
        """Every robot is back (after the settling lease), or the grace ran out."""
        return now >= self.until or (now >= self.settled and self.robots <= alive)
