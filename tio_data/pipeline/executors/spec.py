"""What every executor shares: the per-task function's signature and where tasks run
(:class:`ExecutorSpec`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

TaskFn = Callable[[Any, int], int]
Advance = Callable[[int], None]  # called by the executor once per finished task


@dataclass(frozen=True)
class ExecutorSpec:
    """Where tasks run: ``local`` (this process when ``workers`` is 1, else a pool of
    ``workers`` processes) or ``ray`` (at most ``workers`` tasks at a time on the Ray
    cluster at ``ray_address``, or ``RAY_ADDRESS``; without either, on a local cluster of
    ``workers`` CPUs started for the build)."""

    kind: Literal["local", "ray"] = "local"
    workers: int = 1
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("local", "ray"):
            raise ValueError(f"unknown executor {self.kind!r}; known: local, ray")
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, not {self.workers}")
