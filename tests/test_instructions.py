"""Every task's instruction reads differently to the text encoders, and training refuses instructions that
would not: all LIBERO suites' (from the installed benchmark) and the ManiSkill tasks'."""

import pytest
import torch

from roboflow4d.envs.maniskill import INSTRUCTIONS
from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.config import ModelConfig, preset
from roboflow4d.model.encoders import byte_readable, check_told_apart, readable_instruction
from roboflow4d.policy.encoders import TextEncoder

pytestmark = pytest.mark.sim  # reads the installed LIBERO benchmark (the libero extra, make setup-libero)
SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
LONG_ENOUGH = 96  # the longest instruction is 88 bytes, and the end-of-text token takes one


@pytest.fixture(scope="module")
def instructions() -> list[str]:
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    found = {suites[name]().get_task(i).language for name in SUITES for i in range(suites[name]().n_tasks)}
    assert len(found) >= 110  # LIBERO's 130 tasks, a few sharing an instruction across suites
    return sorted(found | set(INSTRUCTIONS.values()))


def test_a_world_model_reading_enough_tokens_tells_every_instruction_apart(instructions):
    config = ModelConfig(text_max_length=LONG_ENOUGH)
    check_told_apart(instructions, lambda text: readable_instruction(config, text), "world model")
    assert all(readable_instruction(config, text) == text for text in instructions)  # nothing is cut


def test_the_cpu_presets_32_tokens_cut_libero_instructions_and_training_says_how_to_fix_it(instructions):
    config = preset("cpu-tiny")
    assert config.text_max_length == 32  # what the ManiSkill recipes were measured with (one task each)
    with pytest.raises(RoboFlow4DError, match=r"read the same to the world model's text encoder .*"
                                              r"--set text_max_length=89 or more"):
        check_told_apart(instructions, lambda text: readable_instruction(config, text), "world model")


def test_the_policys_text_encoder_reads_word_order(instructions):
    check_told_apart(instructions, lambda text: byte_readable(text, LONG_ENOUGH), "policy")
    torch.manual_seed(0)
    encoder = TextEncoder(64, LONG_ENOUGH)
    features = encoder(instructions)
    distances = torch.cdist(features, features) + torch.eye(len(instructions)) * 1e9
    assert distances.min() > 1e-3  # every pair apart, a fresh encoder already
    # the same bytes in another order: a mean of byte embeddings alone would read these two alike
    swapped = ["stack the left bowl on the right bowl and place them in the tray",
               "stack the right bowl on the left bowl and place them in the tray"]
    assert sorted(swapped[0]) == sorted(swapped[1]) and set(swapped) <= set(instructions)
    a, b = encoder(swapped)
    assert (a - b).norm() > 1e-3
