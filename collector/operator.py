"""The operator: who empties the workcell, places objects, and decides when something fails.

`PromptOperator` asks a person (through an `ask` callable the CLI provides, so this module
never touches the terminal itself); `SimAutoPlacer` lets the simulator place the object and
answers the questions a person would (it skips a view that keeps failing its checks, and
clears a simulated protective stop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from datasets.errors import SessionError
from datasets.session import BACKGROUND

# What the operator can answer when a capture keeps failing or the arm stopped itself,
# and the key that answers it.
SKIP, RETRY, STOP = "skip", "retry", "stop"
KEYS = {SKIP: "s", RETRY: "r", STOP: "t"}


class Operator(Protocol):
    def prepare_background(self, resuming: bool, pass_name: str = BACKGROUND) -> None:
        """Make sure the workcell is empty (for the background pass or a re-capture)."""

    def prepare_round(
        self, pass_name: str, objects: list[str], previous: list[dict[str, Any]] | None
    ) -> list[dict[str, Any]]:
        """Place `objects` (or confirm the `previous` placement is untouched when resuming)
        and return one JSON-able record per object, k-th record = mask value k."""

    def prepare_clutter_round(
        self,
        pass_name: str,
        new: str,
        scene: list[dict[str, Any]],
        previous: list[dict[str, Any]] | None,
    ) -> list[dict[str, Any]]:
        """Add `new` to the workcell without clearing or moving the `scene` the previous
        round left (or confirm the `previous` placement of this round when resuming); one
        record per object now in the workcell, k-th record = mask value k, `new` last."""

    def choose(self, problem: str, choices: tuple[str, ...]) -> str:
        """One of `choices` (SKIP, RETRY, STOP) after telling the operator `problem`."""

    def protective_stop(self, problem: str, arm: Any) -> str:
        """The arm stopped itself: RETRY once it is cleared, or STOP."""

    def say(self, message: str) -> None:
        """Tell the operator something that needs no answer (a drift figure)."""


def _menu(choices: tuple[str, ...]) -> str:
    """E.g. "[s]kip view, [r]etry, s[t]op"."""
    labels = {SKIP: "skip view"}
    out = []
    for c in choices:
        label, key = labels.get(c, c), KEYS[c]
        i = label.index(key)
        out.append(f"{label[:i]}[{key}]{label[i + 1 :]}")
    return ", ".join(out)


class PromptOperator:
    """Tells a person what to do and waits for them to confirm or choose."""

    def __init__(self, ask: Callable[[str], str | None], say: Callable[[str], None] = print):
        self.ask = ask
        self._say = say

    def prepare_background(self, resuming: bool, pass_name: str = BACKGROUND) -> None:
        if pass_name == BACKGROUND:
            self.ask("Empty the workcell for the background pass, then press Enter")
        else:
            self.ask(
                f"{pass_name}: take every object out (the workcell empty, as in the background "
                "pass) to check that it did not move, then press Enter"
            )

    def prepare_round(self, pass_name, objects, previous):
        if previous is not None:
            self.ask(
                f"Resuming {pass_name}: leave {', '.join(objects)} exactly where it was, "
                "then press Enter"
            )
            return previous
        self.ask(f"{pass_name}: place {', '.join(objects)} in the workcell, then press Enter")
        return [{"name": name} for name in objects]

    def prepare_clutter_round(self, pass_name, new, scene, previous):
        if previous is not None:
            self.ask(
                f"Resuming {pass_name}: leave every object exactly where it is, then press Enter"
            )
            return previous
        there = ", ".join(o["name"] for o in scene) or "nothing yet"
        self.ask(
            f"{pass_name}: add {new} to the workcell without moving what is in it ({there}); "
            "it may touch, lean on or cover them. Then press Enter"
        )
        return _scene_records([*scene, {"name": new}])

    def choose(self, problem: str, choices: tuple[str, ...]) -> str:
        while True:
            answer = (self.ask(f"{problem}. {_menu(choices)}?") or "").strip().lower()
            for c in choices:
                if answer in (c, KEYS[c]):
                    return c

    def protective_stop(self, problem: str, arm: Any) -> str:
        return self.choose(f"{problem}; clear it on the pendant first", (RETRY, STOP))

    def say(self, message: str) -> None:
        self._say(message)


class SimAutoPlacer:
    """Places objects in the simulator's world at random resting poses (seeded per round),
    and plays the person at the rig: skips a view that keeps failing, clears a simulated
    protective stop and retries."""

    def __init__(
        self,
        world: Any,
        seed: int = 0,
        say: Callable[[str], None] | None = None,
        mistakes: dict[int, str] | None = None,
    ):
        self.world = world
        self.seed = seed
        self._say = say
        # clutter rounds in which this "person" also removes or moves an earlier object
        # (index -> "remove" | "move"): the bad input the clutter labeler must catch
        self.mistakes = dict(mistakes or {})
        self.mistakes_made: dict[str, str] = {}  # pass -> what was done, for the round note
        self.answers: list[tuple[str, str]] = []  # (problem, answer), for tests

    def prepare_background(self, resuming: bool, pass_name: str = BACKGROUND) -> None:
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

    def prepare_clutter_round(self, pass_name, new, scene, previous):
        index = int(pass_name.rsplit("-", 1)[-1])
        self.world.begin_pass("round", index=index)
        if previous is not None:
            self.world.restore(previous)
            return previous
        # the scene as the previous round left it, under this round's conditions
        self.world.restore([{k: v for k, v in r.items() if k != "sim_pass"} for r in scene])
        records = self.world.add(new, rng=np.random.default_rng([self.seed, index]))
        mistake = self.mistakes.get(index)
        if mistake is not None and len(records) > 1:
            rng = np.random.default_rng([self.seed, index, 0x0E])
            victim = int(rng.integers(len(records) - 1))  # one of the earlier objects
            self.world.disturb(victim, mistake, rng)
            records = self.world.records()
            self.mistakes_made[pass_name] = f"{mistake} {records[victim]['name']}"
        return records

    def choose(self, problem: str, choices: tuple[str, ...]) -> str:
        answer = SKIP if SKIP in choices else choices[-1]
        self.answers.append((problem, answer))
        return answer

    def protective_stop(self, problem: str, arm: Any) -> str:
        clear = getattr(arm, "clear_protective_stop", None)
        if not callable(clear):
            self.answers.append((problem, STOP))
            return STOP
        clear()
        self.answers.append((problem, RETRY))
        return RETRY

    def say(self, message: str) -> None:
        if self._say is not None:
            self._say(message)


def _scene_records(objects: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Records of the objects in a workcell, k-th = mask value k."""
    return [{**o, "mask_value": k} for k, o in enumerate(objects, start=1)]


MISTAKES = ("remove", "move")


def parse_mistakes(text: str) -> dict[int, str]:
    """ "remove@2,move@4" -> {2: "remove", 4: "move"} (clutter rounds, simulator only)."""
    out: dict[int, str] = {}
    for part in (p.strip() for p in (text or "").split(",")):
        if not part:
            continue
        kind, _, at = part.partition("@")
        if kind not in MISTAKES or not at.isdigit():
            raise SessionError(
                f"--operator-mistakes: expected KIND@ROUND with KIND remove or move, like "
                f"remove@2,move@4; got {part!r}"
            )
        out[int(at)] = kind
    return out


def make_operator(
    auto_place: bool,
    camera: Any,
    seed: int,
    ask: Callable[[str], str | None],
    say: Callable[[str], None] | None = None,
    mistakes: str = "",
) -> Operator:
    if not auto_place:
        return PromptOperator(ask, say or (lambda message: None))
    world = getattr(camera, "world", None)
    if world is None:
        raise SessionError(
            "--auto-place needs the simulated camera (it places objects in the simulator's "
            f"world); the {type(camera).__name__} cannot place objects, so drop --auto-place"
        )
    return SimAutoPlacer(world, seed, say, parse_mistakes(mistakes))
