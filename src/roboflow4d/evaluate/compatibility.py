"""What a closed-loop evaluation checks before its first episode: the task exists, and the policy and the
planner were trained for it and for each other. Each mismatch is a one-line error naming the fix."""

from __future__ import annotations

from pathlib import Path

from roboflow4d.checkpoint import TRAINED_ON, read_model_meta
from roboflow4d.errors import RoboFlow4DError

ORACLE = "oracle"  # the --planner value of the expert's own flow
POLICY_CONFIG, PLANNER_CONFIG = "policy_config.json", "config.json"


def model_folder(path: str | Path, config_name: str) -> Path:
    """A training run folder (train-policy, train-flow) or the model folder inside it."""
    path = Path(path)
    return path / "model" if (path / "model" / config_name).is_file() else path


def env_instruction(env_id: str) -> str:
    """The instruction of a ManiSkill or LIBERO task; an unknown id is refused with the known ones."""
    from roboflow4d.envs.libero import is_libero

    if is_libero(env_id):
        from roboflow4d.envs.libero import get_task

        return get_task(env_id).instruction
    from roboflow4d.envs.maniskill import INSTRUCTIONS, check_env_id

    check_env_id(env_id)
    return INSTRUCTIONS[env_id]


MODEL_FILES = {"policy": (POLICY_CONFIG, "policy.safetensors", "policy"),
               "planner": (PLANNER_CONFIG, "model.safetensors", "RoboFlow4D model")}


def folder_meta(path: str | Path, kind: str) -> dict:
    """The saved description of a policy or planner folder (``kind``: "policy" or "planner"), or of the
    training run folder holding it; a folder that is not one is refused by name."""
    config_name, weights_name, what = MODEL_FILES[kind]
    return read_model_meta(model_folder(path, config_name), weights_name=weights_name, config_name=config_name,
                           what=what)


def trained_instructions(meta: dict) -> list[str] | None:
    """The instructions a saved model was trained on (None for a folder saved before it recorded them)."""
    return (meta.get(TRAINED_ON) or {}).get("instructions")


def _check_trained_on(meta: dict, instruction: str, what: str, env_id: str) -> None:
    known = trained_instructions(meta)
    if known and instruction not in known:  # folders saved before the record name no task: nothing to check
        raise RoboFlow4DError(f"{what} was trained on {' / '.join(map(repr, known))}, not {env_id} "
                              f"({instruction!r}): use one trained on {env_id}'s demos, or --env of its task")


def _planner_meta(planner: str | Path, token_file: str | None) -> dict:
    """A planner's saved description, as its folder holds it or as its server reports it."""
    from roboflow4d.serve import is_planner_url

    if is_planner_url(str(planner)):
        from roboflow4d.serve.client import client_for

        health = client_for(str(planner), token_file).health()
        return {TRAINED_ON: health.get("trained_on"),
                "model": {k: health.get(k) for k in ("num_points", "num_keyframes")}}
    return folder_meta(planner, "planner")


def check_loop_models(env_id: str, policy: str | Path, planner: str | Path | None, *,
                      planner_token_file: str | None = None) -> None:
    """Refuse, before any simulator starts, an unknown ``env_id``, a policy or planner trained on another task,
    and a planner whose plans (N points, K keyframes) are not the shape the policy reads. A served planner
    (``ws://`` URL) is asked for its description."""
    instruction = env_instruction(env_id)
    policy_meta = folder_meta(policy, "policy")
    _check_trained_on(policy_meta, instruction, f"the policy {policy}", env_id)
    if planner is None or str(planner) == ORACLE:
        return
    planner_meta = _planner_meta(planner, planner_token_file)
    _check_trained_on(planner_meta, instruction, f"the planner {planner}", env_id)
    reads = policy_meta.get("policy", {})
    makes = planner_meta.get("model", {})
    if reads.get("use_flow") and (reads.get("num_points"), reads.get("num_keyframes")) != (
            makes.get("num_points"), makes.get("num_keyframes")):
        raise RoboFlow4DError(
            f"the policy reads plans of N={reads.get('num_points')} points and K={reads.get('num_keyframes')} "
            f"keyframes, the planner {planner} makes N={makes.get('num_points')}, K={makes.get('num_keyframes')}: "
            "train both on flows of the same make-flows --num-points and --num-keyframes")
