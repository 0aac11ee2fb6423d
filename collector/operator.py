"""The operator: who empties the workcell and places objects between passes.

`PromptOperator` asks a person (through an `ask` callable the CLI provides, so this module
never touches the terminal itself); `SimAutoPlacer` lets the simulator place the object.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from datasets.errors import SessionError


class Operator(Protocol):
    def prepare_background(self, resuming: bool) -> None:
        """Make sure the workcell is empty."""

    def prepare_round(
        self, pass_name: str, objects: list[str], previous: list[dict[str, Any]] | None
    ) -> list[dict[str, Any]]:
        """Place `objects` (or confirm the `previous` placement is untouched when resuming)
        and return one JSON-able record per object, k-th record = mask value k."""


class PromptOperator:
    """Tells a person what to do and waits for them to confirm."""

    def __init__(self, ask: Callable[[str], None]):
        self.ask = ask

    def prepare_background(self, resuming: bool) -> None:
        self.ask("Empty the workcell for the background pass, then press Enter")

    def prepare_round(self, pass_name, objects, previous):
        if previous is not None:
            self.ask(
                f"Resuming {pass_name}: leave {', '.join(objects)} exactly where it was, "
                "then press Enter"
            )
            return previous
        self.ask(f"{pass_name}: place {', '.join(objects)} in the workcell, then press Enter")
        return [{"name": name} for name in objects]


class SimAutoPlacer:
    """Places objects in the simulator's world at random resting poses (seeded per round)."""

    def __init__(self, world: Any, seed: int = 0):
        self.world = world
        self.seed = seed

    def prepare_background(self, resuming: bool) -> None:
        self.world.clear()
        self.world.begin_pass("background")

    def prepare_round(self, pass_name, objects, previous):
        index = int(pass_name.rsplit("-", 1)[-1])
        self.world.begin_pass("round", index=index)
        if previous is not None:
            self.world.restore(previous)
            return previous
        rng = np.random.default_rng([self.seed, index])
        return self.world.place(objects, rng=rng)


def make_operator(auto_place: bool, camera: Any, seed: int, ask: Callable[[str], None]) -> Operator:
    if not auto_place:
        return PromptOperator(ask)
    world = getattr(camera, "world", None)
    if world is None:
        raise SessionError(
            "--auto-place needs the simulated camera (it places objects in the simulator's "
            f"world); the {type(camera).__name__} cannot place objects, so drop --auto-place"
        )
    return SimAutoPlacer(world, seed)
