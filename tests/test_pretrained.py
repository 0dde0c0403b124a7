"""Pretrained encoders from tiny models saved locally: loaded from a folder, saved into the model folder, and a
saved model loaded with no source folder and no network; a hub id that cannot be fetched is a one-line error."""

import re
import shutil
import socket

import pytest
import torch
from tiny import TINY, TINY_POLICY, tiny_batch

from roboflow4d.errors import RoboFlow4DError
from roboflow4d.model.roboflow4d import RoboFlow4D

WORDS = ["[PAD]", "</s>", "[UNK]", "push", "the", "cube", "to", "goal", "region", "pick", "up"]


def _tiny_dinov2(folder):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(1)
    model = Dinov2Model(Dinov2Config(image_size=TINY.image_size, patch_size=8, hidden_size=32, num_hidden_layers=1,
                                     num_attention_heads=2, intermediate_size=64))
    model.save_pretrained(folder)
    return model


def _tiny_siglip(folder):
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, SiglipConfig, SiglipModel

    words = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="[UNK]"))
    words.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=words, pad_token="[PAD]", eos_token="</s>",
                            unk_token="[UNK]").save_pretrained(folder)
    torch.manual_seed(2)
    common = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64)
    model = SiglipModel(SiglipConfig(
        text_config=dict(vocab_size=len(WORDS), max_position_embeddings=TINY.text_max_length, pad_token_id=0,
                         eos_token_id=1, bos_token_id=None, **common),
        vision_config=dict(image_size=TINY.image_size, patch_size=8, **common)))
    model.save_pretrained(folder)
    return model


@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test."""
    def refuse(*args, **kwargs):
        raise AssertionError("a network connection was attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants

    # read once at import: without this the hub client retries the refused connection for ~20 s first
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)


def test_pretrained_encoders_load_from_folders_and_a_saved_model_needs_neither_them_nor_the_network(tmp_path,
                                                                                                   no_network):
    dino, siglip = _tiny_dinov2(tmp_path / "dino"), _tiny_siglip(tmp_path / "siglip")
    config = TINY.replace(vision_weights=str(tmp_path / "dino"), text_weights=str(tmp_path / "siglip"))
    torch.manual_seed(0)
    model = RoboFlow4D(config).eval()
    for name, value in dino.state_dict().items():  # the pretrained weights, not a fresh initialisation
        assert torch.equal(model.observation.dinov2.state_dict()[name], value), name
    assert torch.equal(model.observation.siglip.text_model.embeddings.token_embedding.weight,
                       siglip.text_model.embeddings.token_embedding.weight)
    ids = model.observation._tokenize(["push the cube"], "cpu")["input_ids"][0]
    assert ids[:4].tolist() == [3, 4, 5, 0]  # the pretrained tokenizer's own vocabulary, then padding
    model.save_pretrained(tmp_path / "model")
    shutil.rmtree(tmp_path / "dino")
    shutil.rmtree(tmp_path / "siglip")  # another machine: the sources are gone
    loaded = RoboFlow4D.from_pretrained(tmp_path / "model")
    batch = tiny_batch(config=config)
    plans = [m.plan(batch["images"], batch["instruction"], batch["query_uv"],
                    generator=torch.Generator().manual_seed(0)) for m in (model, loaded)]
    torch.testing.assert_close(plans[0], plans[1], rtol=0, atol=0)


def test_a_hub_id_that_cannot_be_fetched_is_a_one_line_error(no_network):
    with pytest.raises(RoboFlow4DError, match=r"DINOv2 \(--vision-weights\) weights 'nobody/no-such-model': no such "
                                              "local folder, and the model hub did not give them") as err:
        RoboFlow4D(TINY.replace(vision_weights="nobody/no-such-model"))
    assert "\n" not in str(err.value)


def test_a_mistyped_weights_folder_is_refused_without_asking_the_hub(tmp_path, monkeypatch):
    from roboflow4d.hub import is_hub_id, load_pretrained

    asked = []
    for name in (str(tmp_path / "dinov2-smal"), "./weights/dinov2", "~/models/siglip", "runs/a/b/model"):
        with pytest.raises(RoboFlow4DError, match=f"weights '{re.escape(name)}': no such folder; give the folder"):
            load_pretrained(asked.append, name, "DINOv2 (--vision-weights)")
    assert asked == []  # nothing went to the hub
    assert is_hub_id("facebook/dinov2-small") and is_hub_id("google/siglip-base-patch16-224")


def test_a_policy_with_a_pretrained_resnet_loads_without_its_source(tmp_path, no_network):
    from transformers import ResNetConfig, ResNetModel

    from roboflow4d.policy.policy import FlowPolicy

    ResNetModel(ResNetConfig(embedding_size=8, hidden_sizes=[8, 16], depths=[1, 1], layer_type="basic")
                ).save_pretrained(tmp_path / "resnet")
    policy = FlowPolicy(TINY_POLICY.replace(vision="resnet18", vision_weights=str(tmp_path / "resnet")))
    policy.save_pretrained(tmp_path / "policy")
    shutil.rmtree(tmp_path / "resnet")
    loaded = FlowPolicy.from_pretrained(tmp_path / "policy")
    for name, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name
