"""Layer strings, presets and the network's shapes and parameter counts."""

from __future__ import annotations

import pytest
import torch

from worldmodel.errors import UnknownPresetError
from worldmodel.gaussian import LOGSIGMA_MAX
from worldmodel.hvae import HierarchicalVAE
from worldmodel.layer_strings import DecoderLayer, EncoderLayer, parse_decoder, parse_encoder, parse_widths
from worldmodel.noise import SampleNoise
from worldmodel.presets import PRESETS, ModelConfig, get_preset


def test_encoder_string_expands_repeats_and_downsamples() -> None:
    layers = parse_encoder("64x2,64d2,32x1,32d8,4d4,1x1")
    assert layers == [
        EncoderLayer(64, None),
        EncoderLayer(64, None),
        EncoderLayer(64, 2),
        EncoderLayer(32, None),
        EncoderLayer(32, 8),
        EncoderLayer(4, 4),
        EncoderLayer(1, None),
    ]


def test_decoder_string_expands_repeats_and_mixins() -> None:
    assert parse_decoder("1x1,4m1,4x2,8m4") == [
        DecoderLayer(1, None),
        DecoderLayer(4, 1),
        DecoderLayer(4, None),
        DecoderLayer(4, None),
        DecoderLayer(8, 4),
    ]
    assert parse_widths("64:32, 1:128") == {64: 32, 1: 128}


@pytest.mark.parametrize(
    ("parser", "spec", "message"),
    [
        (parse_encoder, "64x2,32x2", "follows resolution 64"),
        (parse_encoder, "64q2", "bad encoder token"),
        (parse_encoder, "", "empty"),
        (parse_encoder, "6d4", "not divisible"),
        (parse_decoder, "1x1,8m4", "comes later or never"),
        (parse_decoder, "1x1,4x2", "without a mix-in"),
        (parse_decoder, "4x1,4m4", "integer factor"),
        (parse_widths, "64-32", "bad width token"),
    ],
)
def test_bad_layer_strings_name_the_problem(parser, spec: str, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message):
        parser(spec)


def test_config_refuses_a_decoder_resolution_the_encoder_never_produces() -> None:
    with pytest.raises(ValueError, match="no encoder activation"):
        ModelConfig(
            name="x", grid_size=64, encoder="64d4,16d16,1x1", decoder="1x1,4m1,64m4", widths="64:8,16:8,4:8,1:8"
        )
    with pytest.raises(ValueError, match="lacks resolutions"):
        ModelConfig(name="x", grid_size=64, encoder="64d64,1x1", decoder="1x1,64m1", widths="64:8")


def test_unknown_preset_is_a_typed_error_listing_the_known_ones() -> None:
    with pytest.raises(UnknownPresetError, match="bev64-cpu"):
        get_preset("bev1024")


def _param_count(config: ModelConfig) -> int:
    with torch.device("meta"):
        return sum(p.numel() for p in HierarchicalVAE(config).parameters())


def test_paper_preset_has_about_32_million_parameters() -> None:
    counts = {name: _param_count(cfg) for name, cfg in PRESETS.items()}
    print("parameter counts:", {k: f"{v / 1e6:.2f} M" for k, v in counts.items()})
    assert 30e6 <= counts["bev256-paper"] <= 34e6
    assert counts["tiny"] < counts["bev64-cpu"] < counts["bev256-paper"]


@pytest.mark.parametrize("name", ["bev256-paper", "bev128"])
def test_large_presets_give_grid_shaped_outputs_on_the_meta_device(name: str) -> None:
    # The meta device runs shape inference only: the 32 M-parameter network is checked without computing.
    config = PRESETS[name]
    g = config.grid_size
    with torch.device("meta"):
        net = HierarchicalVAE(config)
        x = torch.zeros(2, 3, g, g)
        terms = net(x, x, [torch.zeros(2, *s) for s in net.latent_shapes()])
        acts = net.encode_partial(x[:1])
        noise = SampleNoise([torch.zeros(3, *s) for s in net.latent_shapes()], None)
        worlds = net.decode_samples(acts, torch.zeros(3, dtype=torch.long), noise, torch.ones(3, 1, 1, 1))
    assert terms.loss.shape == (2,)
    assert worlds.shape == (3, 2, g, g)


@pytest.mark.parametrize("name", ["bev64-cpu", "bev64-s2d", "tiny"])
def test_small_presets_run_forward_and_sample_for_real(name: str) -> None:
    config = PRESETS[name]
    g = config.grid_size
    torch.manual_seed(0)
    net = HierarchicalVAE(config)
    x = torch.rand(2, 3, g, g) * 2 - 1
    terms = net(x, x, [torch.randn(2, *s) for s in net.latent_shapes()])
    assert terms.loss.shape == (2,) and torch.isfinite(terms.loss).all()
    with torch.inference_mode():
        acts = net.encode_partial(x[:1])
        noise = SampleNoise([torch.randn(3, *s) for s in net.latent_shapes()], None)
        worlds = net.decode_samples(acts, torch.zeros(3, dtype=torch.long), noise, torch.ones(3, 1, 1, 1))
    assert worlds.shape == (3, 2, g, g)
    assert float(worlds.min()) >= 0.0 and float(worlds.max()) <= 1.0


def test_the_stem_runs_the_network_at_a_coarser_grid_and_answers_per_cell() -> None:
    config = PRESETS["bev64-s2d"]
    assert config.stem == 2 and config.network_grid == 32
    net = HierarchicalVAE(config)
    x = torch.zeros(1, 3, 64, 64)
    acts = net.encode_partial(x)
    assert max(acts) == 32 and net.partial_encoder.in_conv.in_channels == 3 * 4
    # The head unfolds 2x2 blocks: one output cell changes when only its own block's parameters change.
    features = torch.zeros(1, net.decoder.out_width, 32, 32)
    with torch.no_grad():
        base = net.head(features)
        features[0, :, 5, 7] = 1.0
        moved = net.head(features)
    changed = (moved != base).any(dim=1)[0].nonzero().tolist()
    assert base.shape == (1, 3, 64, 64)
    assert sorted({(r // 2, c // 2) for r, c in changed}) == [(5, 7)]


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"stem": 3}, "not a multiple of the stem"),
        ({"stem": 4}, "encoder starts at 32, the network's grid is 16"),
    ],
)
def test_a_stem_that_does_not_fit_the_layer_strings_is_refused(fields: dict[str, int], message: str) -> None:
    values = {**PRESETS["bev64-s2d"].model_dump(), **fields}
    with pytest.raises(ValueError, match=message):
        ModelConfig.model_validate(values)


def test_residual_outputs_are_scaled_by_sqrt_one_over_depth() -> None:
    torch.manual_seed(0)
    deep = ModelConfig(
        name="deep", grid_size=64, encoder="64x16,64d64,1x1", decoder="1x1,64m1,64x15", widths="64:8,1:8"
    )
    shallow = ModelConfig(name="shallow", grid_size=64, encoder="64x1,64d64,1x1", decoder="1x1,64m1", widths="64:8,1:8")
    w_deep = HierarchicalVAE(deep).decoder.blocks[1].resnet.c4.weight.std().item()
    torch.manual_seed(0)
    w_shallow = HierarchicalVAE(shallow).decoder.blocks[1].resnet.c4.weight.std().item()
    assert w_deep / w_shallow == pytest.approx((2 / 16) ** 0.5, rel=0.15)


def _plain_decode(net: HierarchicalVAE, acts: dict[int, torch.Tensor], index: torch.Tensor, eps, temp):  # type: ignore[no-untyped-def]
    """The decoder as the training path's blocks compute it: gathered activations, whole q_ψ and prior heads."""
    states = net.decoder._start()
    for block, e in zip(net.decoder._typed_blocks, eps, strict=True):
        x = block._inputs(states, e.shape[0], e)
        a = acts[block.resolution].index_select(0, index)
        m_mu, m_logsigma = block.partial(torch.cat([x, a], dim=1)).chunk(2, dim=1)
        _, _, x_prior = block._prior(x)
        z = m_mu + torch.exp(m_logsigma.clamp(max=LOGSIGMA_MAX)) * e * temp  # a draw caps its scale
        states[block.resolution] = block.resnet(x + x_prior + block.z_proj(z))
    return states[net.config.grid_size]


@pytest.mark.parametrize("owners", [[0, 0, 0], [1, 0, 1, 1, 0]])
# None: one group. 300 KiB: tiny's 64² states (128 KiB per sample) go in pairs, coarser ones all together.
# 1 byte: every sample alone from the first block on.
@pytest.mark.parametrize(("group_bytes", "last_group"), [(None, 5), (300 * 1024, 2), (1, 1)])
def test_factored_sampling_path_equals_the_plain_blocks(
    owners: list[int], group_bytes: int | None, last_group: int
) -> None:
    # Sampling regroups the q_ψ and prior heads (per-state half of the first conv broadcast, prior mean/scale
    # skipped). Every weight is randomised, the zero-initialised ones included, so no term hides behind a zero.
    torch.manual_seed(3)
    net = HierarchicalVAE(PRESETS["tiny"]).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)
    g = net.config.grid_size
    states = 1 + max(owners)
    x = torch.rand(states, 3, g, g) * 2 - 1
    index = torch.tensor(owners)
    eps = [torch.randn(len(owners), *s) for s in net.latent_shapes()]
    temp = torch.linspace(0.5, 1.5, len(owners)).view(-1, 1, 1, 1)
    with torch.inference_mode():
        acts = net.encode_partial(x)
        groups = list(net.decoder.forward_sample(acts, index, eps, temp, group_bytes))
        plain = _plain_decode(net, acts, index, eps, temp)
    spans = [(start, stop) for start, stop, _ in groups]
    assert spans == [(i, min(i + last_group, len(owners))) for i in range(0, len(owners), last_group)]
    fast = torch.cat([features for _, _, features in groups])
    assert float(plain.abs().max()) > 1.0  # the comparison is not between two near-zero tensors
    torch.testing.assert_close(fast, plain, rtol=1e-4, atol=1e-4)
