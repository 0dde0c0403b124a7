"""``roboflow4d reproduce``: the paper's ManiSkill3 table, trained and evaluated here, stage by stage.

For each task the stages are, in order (each one a ``roboflow4d`` command, run as a subprocess):

    collect -> flows -> policy-P-F (train-policy, eval-policy) -> eval-P-F

for every policy P in {dp, dit} and flow source F in {none, model, oracle}, and the world model's own:

    world-demos -> world-flows -> world-views-* -> world (train-flow, eval-flow on the held-out split)
    test-demos -> test-flows -> world-test (eval-flow on the sealed test file)

each task's named recipe (:mod:`roboflow4d.recipes`: its demos, flow settings, goal views and preset; a
task without one: ``cpu-tiny`` on the policies' flows). ``model``: plans of the task's world model, at
training time from the cached flow samples (of ``plan-flows`` when the model's history starts at the
episode's first frame) and in the loop from the planner.
``oracle``: the ground-truth flows at training time, and in the loop the expert's own future flow from a
privileged motion-planning rollout of the same seed (:mod:`roboflow4d.loop.oracle`), the upper bound.
On PushCube the fast/slow ratio r is also ablated (dp with model plans, a plan every r = 4, 2, 1 action
chunks). A finished stage writes a small JSON record into the results folder
(``docs/results/maniskill/TASK/STAGE.json``, committed with the project): the exact commands, the
settings, the result summary, wall time, machine and date. Re-run the command and recorded stages are
skipped, so the reproduction continues where it stopped, on this machine or another. A stage whose
settings changed (or those of a stage it depends on) runs again. The large artifacts (demos, flow files,
checkpoints) live in the work folder; when a stage must run and the artifacts of a recorded stage it
depends on are missing (a fresh machine), that stage runs again first, with the same seed; when it gets
the very same result its record stays, listing the rebuild under ``rebuilt``.

``roboflow4d reproduce --report`` (and every run, at its end) writes ``docs/results/maniskill.md`` from
the records (:mod:`roboflow4d.reproduce.report`).

Several drivers may run side by side on one work folder (e.g. ``--only`` with disjoint stages, one per
core). A stage runs under a lock file beside its output; a driver that needs a stage another one is
running waits for it and then uses its record instead of running it again. Until a stage finishes, a
marker beside its output says so: a recorded stage whose artifacts are being remade (or were left half-made)
is not used until its run is over.
"""

from roboflow4d.reproduce.driver import reproduce
from roboflow4d.reproduce.stages import ReproduceConfig

__all__ = ["ReproduceConfig", "reproduce"]
