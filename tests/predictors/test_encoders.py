"""Encoders: the offline ImageNet EfficientNet-Lite0 really is pre-trained, text CLS embeddings, transformers models."""
from __future__ import annotations

import matplotlib.cbook
import numpy as np
import pytest
import torch
from PIL import Image

from predictors import efficientnet_lite as lite
from predictors.encoders import (ImageEncoder, ImageEncoderConfig, LoraSettings, TextEncoder, TextEncoderConfig,
                                 has_cls_row_only_pass, resize_raster, resolve_pretrained)
from simeval.errors import UserError

MILITARY_UNIFORM = 652  # ImageNet class of the Grace Hopper portrait (the classic torchvision sample)


def _grace_hopper(size: int = 224) -> torch.Tensor:
    img = Image.open(matplotlib.cbook.get_sample_data("grace_hopper.jpg", asfileobj=False)).convert("RGB")
    w, h = img.size
    s = min(w, h)
    img = img.crop(((w - s) // 2, (h - s) // 2, (w + s) // 2, (h + s) // 2)).resize((size, size), Image.BILINEAR)
    x = torch.from_numpy(np.asarray(img).copy()).permute(2, 0, 1)[None].float() / 255
    return (x - torch.tensor(lite.IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(lite.IMAGENET_STD).view(1, 3, 1, 1)


def test_efficientnet_lite0_weights_are_imagenet_pretrained():
    model = lite.load_pretrained()
    with torch.inference_mode():
        probs = model(_grace_hopper()).softmax(-1)[0]
        untrained = lite.EfficientNetLite0().eval()(_grace_hopper()).softmax(-1)[0]
    assert int(probs.argmax()) == MILITARY_UNIFORM
    assert float(probs[MILITARY_UNIFORM]) > 0.2
    assert float(untrained.max()) < 0.05  # a random network is nowhere near as sure of anything
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(4.65e6, rel=0.02)  # EfficientNet-Lite0's size


def test_image_encoder_frozen_stage_is_cached_shape_and_trained_part_gets_gradients():
    enc = ImageEncoder(ImageEncoderConfig(image_size=64, frozen_blocks=12))
    rasters = [np.random.default_rng(i).integers(0, 255, (500, 500, 3), dtype=np.uint8) for i in range(3)]
    feats = enc.frozen_features(rasters)
    assert feats[0].dtype == torch.float16 and feats[0].shape == (192, 2, 2)
    enc.train()
    emb = enc.embed_features(feats)
    assert emb.shape == (3, lite.FEATURE_DIM)
    emb.sum().backward()
    assert enc.net._blocks[0]._depthwise_conv.weight.grad is None  # frozen
    assert enc.net._blocks[15]._project_conv.weight.grad is not None  # trained
    assert not enc.net._blocks[0]._bn1.training and enc.net._blocks[15]._bn1.training


def test_resize_keeps_thin_lines():
    raster = np.zeros((500, 500, 3), np.uint8)
    raster[:, 250] = 255  # a 1 px lane
    small = resize_raster(raster, 100)
    # area averaging over 5 x 5 px blocks: the lane's block column keeps a fifth of its brightness in every row,
    # every other column stays black, and the image's total light is kept (a nearest-pixel resize gives 255 or 0)
    assert small.shape == (100, 100, 3) and small.dtype == np.uint8
    assert (small[:, 50] == 255 // 5).all()
    assert not np.delete(small, 50, axis=1).any()
    assert int(small.sum(dtype=np.int64)) * 25 == int(raster.sum(dtype=np.int64))


@pytest.fixture(scope="module")
def minilm():
    return TextEncoder(TextEncoderConfig(frozen=True))


def test_text_cls_embedding_with_dynamic_padding(minilm):
    prompts = ["Current Speed: 3.20[m/s]", "Category: vehicle.car\nCurrent Speed: 12.00[m/s]\n" * 8]
    alone = minilm.frozen_features(prompts[:1])[0]
    batched = minilm.frozen_features(prompts)
    assert alone.shape == (384,)
    torch.testing.assert_close(batched[0], alone, atol=1e-4, rtol=1e-4)  # padding does not change the CLS vector
    ids = minilm.tokenize(prompts)
    assert ids[0][0] == minilm.tokenizer.cls_token_id and len(ids[0]) < len(ids[1])


@pytest.fixture
def two_torch_threads():
    """torch's intra-op threads at 2 for the test (the parallel feature path needs more than one), then as before."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_text_is_truncated_at_max_length(minilm):
    ids = minilm.tokenize(["lane 1.00 2.00 " * 400])
    assert len(ids[0]) == 512


def test_loading_the_encoder_prints_no_progress_bar_and_leaves_transformers_bars_on(capfd):
    from transformers.utils import logging as hf_logging

    TextEncoder(TextEncoderConfig(frozen=True))
    assert "Loading weights" not in capfd.readouterr().err
    assert hf_logging.is_progress_bar_enabled()  # only for the load: a user's own transformers bars stay on


def test_missing_weights_say_where_they_were_looked_for(tmp_path):
    with pytest.raises(UserError, match=r"microsoft/resnet-152.*Hugging Face cache"):
        ImageEncoder(ImageEncoderConfig(model="microsoft/resnet-152", frozen_blocks=0))
    with pytest.raises(UserError, match="not found"):
        resolve_pretrained(str(tmp_path / "no-such-model"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="config.json"):
        resolve_pretrained(str(tmp_path / "empty"))


@pytest.mark.parametrize("kind", ["resnet", "beit"])
def test_transformers_image_models_from_a_local_folder(tmp_path, kind):
    # tiny randomly initialised models of the paper's architectures, saved and loaded through AutoModel
    from transformers import BeitConfig, BeitModel, ResNetConfig, ResNetModel

    if kind == "resnet":
        model = ResNetModel(ResNetConfig(embedding_size=8, hidden_sizes=[8, 16], depths=[1, 1], layer_type="basic"))
        dim = 16
    else:
        model = BeitModel(BeitConfig(image_size=32, patch_size=8, hidden_size=16, num_hidden_layers=1,
                                     num_attention_heads=2, intermediate_size=32, use_mean_pooling=True))
        dim = 16
    model.save_pretrained(tmp_path / kind)
    enc = ImageEncoder(ImageEncoderConfig(model=str(tmp_path / kind), image_size=32, frozen_blocks=0))
    rasters = [np.full((500, 500, 3), 100 + i, np.uint8) for i in range(2)]
    emb = enc.embed_features(enc.frozen_features(rasters))
    assert emb.shape == (2, dim) == (2, enc.dim)


def test_features_are_the_same_bits_whatever_torchs_threads(minilm, two_torch_threads):
    """What a worker process of one torch thread computes is what the caller of two computes, batches on two
    threads or one batch alone: EfficientNet-Lite0's frozen blocks (float16, as cached; its convolutions' sums
    depend on the thread count) and MiniLM's CLS states."""
    encoder = ImageEncoder(ImageEncoderConfig(model="efficientnet-lite0", image_size=64, frozen_blocks=15))
    rasters = list(np.random.default_rng(0).integers(0, 256, size=(40, 64, 64, 3), dtype=np.uint8))
    prompts = [f"Current Speed: {i}.20[m/s]\n" + "Lane: 1.25 -3.50\n" * (i % 5) for i in range(12)]
    image_two, image_alone_two = torch.stack(encoder.frozen_features(rasters)), encoder.frozen_features(rasters[:3])
    text_two, text_alone_two = torch.stack(minilm.frozen_features(prompts)), minilm.frozen_features(prompts[:1])
    torch.set_num_threads(1)  # a worker's
    assert torch.equal(image_two, torch.stack(encoder.frozen_features(rasters)))  # 2 batches: 32 + 8
    assert torch.equal(torch.stack(image_alone_two), torch.stack(encoder.frozen_features(rasters[:3])))
    assert torch.equal(text_two, torch.stack(minilm.frozen_features(prompts)))  # 2 batches: 8 + 4
    assert torch.equal(text_alone_two[0], minilm.frozen_features(prompts[:1])[0])
    assert image_two.dtype == torch.float16 and image_two.shape[0] == 40


# prompts of 6 to ~150 tokens: one batch pads all but the longest
PROMPTS_OF_LENGTHS = ["Current Speed: 3.20[m/s]", "Category: vehicle.car\nCurrent Speed: 12.00[m/s]\n" * 8,
                      "Lane: 1.25 -3.50 2.00 -4.75\n" * 12]


def _full_model_cls(encoder: TextEncoder, ids: list[torch.Tensor]) -> torch.Tensor:
    """The reference: the whole transformers model's (peft's, with LoRA) last_hidden_state[:, 0], padded by hand."""
    input_ids = torch.nn.utils.rnn.pad_sequence(ids, batch_first=True, padding_value=encoder.tokenizer.pad_token_id)
    mask = torch.nn.utils.rnn.pad_sequence([torch.ones_like(t) for t in ids], batch_first=True)
    return encoder.model(input_ids=input_ids, attention_mask=mask).last_hidden_state[:, 0]  # (B, hidden)


def _lora_with_trained_adapters() -> TextEncoder:
    """MiniLM with LoRA adapters whose B is not peft's initial zero (a zero B adds nothing to compare)."""
    encoder = TextEncoder(TextEncoderConfig(lora=LoraSettings(), dropout=0.0))
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in encoder.model.named_parameters():
            if "lora_B" in name:
                p.copy_(torch.randn(p.shape, generator=generator) * 0.05)
    return encoder


def _assert_cls_row_only_pass_is_the_full_models(encoder: TextEncoder) -> None:
    assert has_cls_row_only_pass(encoder.model.config)
    ids = encoder.tokenize(PROMPTS_OF_LENGTHS)
    assert len({len(t) for t in ids}) == 3
    with torch.no_grad():
        for batch in (ids, ids[1:2]):
            full = _full_model_cls(encoder, batch)
            assert (encoder.encode_ids(batch) - full).abs().max() <= 1e-5


@pytest.mark.parametrize("case", ["frozen", "dropout", "lora-train"])
def test_minilm_cls_row_only_last_layer_is_the_full_models_cls(minilm, case):
    """encode_ids computes MiniLM's last layer at the CLS row alone; the CLS state is the full model's within 1e-5,
    padded in one batch or alone, with a non-zero dropout in eval mode, in training with dropout 0 and with LoRA."""
    if case == "frozen":
        _assert_cls_row_only_pass_is_the_full_models(minilm)
        assert minilm.cache_identity.endswith("|cls-row")  # never the full pass's cached features ("|cls")
    elif case == "lora-train":
        _assert_cls_row_only_pass_is_the_full_models(_lora_with_trained_adapters().train())
    else:  # one encoder (one load): dropout 0.3 in eval mode, then 0 in training mode
        encoder = TextEncoder(TextEncoderConfig(dropout=0.3)).eval()
        _assert_cls_row_only_pass_is_the_full_models(encoder)
        for module in encoder.model.modules():
            if isinstance(module, torch.nn.Dropout):
                module.p = 0.0
            if hasattr(module, "dropout_prob"):  # transformers 4.x's sdpa attention reads its own copy
                module.dropout_prob = 0.0
        encoder.train()
        _assert_cls_row_only_pass_is_the_full_models(encoder)


def test_fine_tuning_step_through_the_cls_row_only_pass_trains_the_last_and_an_earlier_layer():
    encoder = TextEncoder(TextEncoderConfig(dropout=0.0)).train()
    layers = encoder.model.encoder.layer
    watched = {"last query": layers[-1].attention.self.query.weight, "last key": layers[-1].attention.self.key.weight,
               "first feed-forward": layers[0].intermediate.dense.weight}
    before = {name: w.detach().clone() for name, w in watched.items()}
    optimizer = torch.optim.SGD(encoder.parameters(), lr=1.0)
    target = torch.randn(2, encoder.dim, generator=torch.Generator().manual_seed(0))
    loss = (encoder.embed_features(encoder.tokenize(PROMPTS_OF_LENGTHS[:2])) - target).square().sum()
    loss.backward()
    optimizer.step()
    for name, w in watched.items():
        assert not torch.equal(w, before[name]), name


def test_a_non_bert_encoder_keeps_the_full_pass(tmp_path, minilm):
    """A DistilBERT (tiny, random, saved with MiniLM's uncased vocabulary) has no CLS-row-only pass: its CLS is the
    full model's and its features keep the full pass's cache identity."""
    from transformers import DistilBertConfig, DistilBertModel

    DistilBertModel(DistilBertConfig(vocab_size=minilm.tokenizer.vocab_size, dim=32, n_layers=2, n_heads=2,
                                     hidden_dim=64)).save_pretrained(tmp_path / "distilbert")
    minilm.tokenizer.save_pretrained(tmp_path / "distilbert")
    encoder = TextEncoder(TextEncoderConfig(model=str(tmp_path / "distilbert"), frozen=True))
    assert not has_cls_row_only_pass(encoder.model.config)
    ids = encoder.tokenize(PROMPTS_OF_LENGTHS)
    with torch.no_grad():
        assert torch.equal(encoder.encode_ids(ids), _full_model_cls(encoder, ids))
    assert torch.equal(torch.stack(encoder.frozen_features(PROMPTS_OF_LENGTHS[:1])), _full_model_cls(encoder, ids[:1]))
    assert encoder.cache_identity.endswith("|cls")


def test_a_pickled_encoder_computes_the_same_bits(minilm):
    """A Ray worker's copy (pickled: its weights in freshly allocated memory) computes the caller's CLS bits: the
    CLS row's few-row matrix products take other sums at another alignment of the weights."""
    import pickle

    prompts = PROMPTS_OF_LENGTHS * 3  # 2 batches: 8 + 1
    assert torch.equal(torch.stack(pickle.loads(pickle.dumps(minilm)).frozen_features(prompts)),
                       torch.stack(minilm.frozen_features(prompts)))


@pytest.mark.parametrize("n, threads, sizes", [
    (21, 2, [5, 5, 5, 6]),  # 8, 8, 5 left one of 2 cores idle through the last pass
    (16, 2, [8, 8]), (9, 2, [4, 5]), (8, 2, [8]), (1, 2, [1]), (0, 2, []),
    (21, 1, [7, 7, 7]), (3, 4, [3]), (17, 4, [4, 4, 4, 5]),
])
def test_prompt_batches_are_even_and_a_multiple_of_the_threads(n, threads, sizes):
    from predictors.encoders import even_batches

    batches = even_batches(list(range(n)), 8, threads)
    assert [len(b) for b in batches] == sizes
    assert [i for b in batches for i in b] == list(range(n))  # in order: sorted prompts stay side by side
