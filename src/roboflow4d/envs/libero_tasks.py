"""A LIBERO task as the scripted expert's steps, read off its BDDL problem: what to move where, what to open,
close, push or turn, and in which order.

The goal predicates say what must hold at the end (``(On X Y)``, ``(In X Y)``, ``(Open R)``, ``(Close R)``,
``(Turnon S)``, ``(Turnoff S)``); the steps are those predicates in the goal's order, with what the goal
leaves implied: a drawer or door that holds a region something is put in is opened first, unless the task
starts with it open, and a ``Close`` comes after the last placement into what it closes. An ``On`` whose
instruction says "push" is a push along the table, not a pick-and-place.
"""

from __future__ import annotations

from dataclasses import dataclass

from roboflow4d.errors import RoboFlow4DError

PLACE, PUSH, OPEN, CLOSE, TURN_ON, TURN_OFF = "place", "push", "open", "close", "turn_on", "turn_off"
# fixtures whose regions lie behind a drawer front or a door (LIBERO's articulated containers)
ARTICULATED = ("wooden_cabinet", "white_cabinet", "microwave")
SURFACES = ("_top_side",)  # regions of an articulated fixture that are on it, not in it


@dataclass(frozen=True)
class Step:
    kind: str  # PLACE, PUSH, OPEN, CLOSE, TURN_ON or TURN_OFF
    subject: str  # the object moved, or the drawer region / door / knob's fixture acted on
    target: str | None = None  # where PLACE and PUSH move the subject: an object or a region


def task_steps(problem: dict) -> list[Step]:
    """The expert's steps for a parsed BDDL problem (``libero.libero.envs.bddl_utils.robosuite_parse_problem``:
    its ``goal_state``, ``initial_state``, ``regions``, ``fixtures`` and ``language_instruction``)."""
    words = problem["language_instruction"]
    words = words.split() if isinstance(words, str) else list(words)
    opened = {p[1] for p in problem["initial_state"] if p[0] == "open"}
    steps: list[Step] = []
    for predicate in problem["goal_state"]:
        kind, *names = predicate
        if kind in ("on", "in"):
            subject, target = names
            container = _container(target, problem)
            if container is not None and container not in opened:
                steps.append(Step(OPEN, container))
                opened.add(container)
            steps.append(Step(PUSH if "push" in words and kind == "on" else PLACE, subject, target))
        elif kind in ("open", "close", "turnon", "turnoff"):
            steps.append(Step({"open": OPEN, "close": CLOSE, "turnon": TURN_ON, "turnoff": TURN_OFF}[kind], names[0]))
            if kind == "open":
                opened.add(names[0])
        else:
            raise RoboFlow4DError(f"{problem.get('problem_name', 'the task')}: the scripted expert has no step for "
                                  f"the goal predicate {kind!r} ({' '.join(predicate)})")
    return _close_last(steps, problem)


def _container(region: str, problem: dict) -> str | None:
    """What must be open to put something in ``region``: the drawer region itself (a cabinet's), the door's
    fixture (a microwave's), or None (a region on the table, on an object, or on a fixture's top)."""
    owner = problem["regions"].get(region, {}).get("target")
    category = next((c for c, names in problem["fixtures"].items() if owner in names), None)
    if category not in ARTICULATED or region.endswith(SURFACES):
        return None
    return owner if category == "microwave" else region


def _close_last(steps: list[Step], problem: dict) -> list[Step]:
    """Each CLOSE moved after the last placement into what it closes (the goal lists it anywhere)."""
    out = [s for s in steps if s.kind != CLOSE]
    for close in (s for s in steps if s.kind == CLOSE):
        into = [i for i, s in enumerate(out)
                if s.kind in (PLACE, PUSH) and _container(s.target, problem) == close.subject]
        out.insert(into[-1] + 1 if into else len(out), close)
    return out
