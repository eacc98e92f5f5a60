"""The texture GAN: per-cell discriminator, masked generator loss, composition of observed and inpainted."""

from __future__ import annotations

import pytest
import torch

from worldmodel.pseudo_gt.config import TextureConfig
from worldmodel.pseudo_gt.texture import (
    CellDiscriminator,
    TextureGenerator,
    TextureInputs,
    UNet,
    discriminator_loss,
    generator_loss,
    sample_noise,
    seeded_noise,
)

TINY = TextureConfig(grid_size=16, gen_width=8, gen_depth=2, disc_width=8, disc_depth=2, max_width=16)


def _inputs() -> TextureInputs:
    road = torch.zeros(2, 16, 16)
    road[:, :, 6:10] = 1.0
    observed = torch.zeros(2, 16, 16)
    observed[:, 8:, :] = 1.0
    m_real = road * observed
    m_fake = road * (1 - observed)
    intensity = m_real * 0.3
    return TextureInputs(road, intensity, m_real, m_fake)


def test_unet_keeps_the_grid_and_the_discriminator_gives_one_logit_per_cell() -> None:
    assert UNet(3, 2, 8, 3, 32, 0.2, norm=True)(torch.zeros(2, 3, 32, 32)).shape == (2, 2, 32, 32)
    t = _inputs()
    assert CellDiscriminator(TINY)(t.road, t.intensity).shape == (2, 16, 16)
    generated = TextureGenerator(TINY)(t).detach()
    assert generated.shape == (2, 16, 16) and float(generated.min()) >= 0 and float(generated.max()) <= 1


def test_composition_keeps_observed_intensity_fills_only_unobserved_road_and_zeroes_the_rest() -> None:
    t = _inputs()
    generated = torch.full((2, 16, 16), 0.8)
    composed = TextureGenerator.compose(t, generated)
    assert torch.all(composed[t.m_real > 0] == 0.3)
    assert torch.all(composed[t.m_fake > 0] == 0.8)
    assert torch.all(composed[t.road == 0] == 0.0)


def test_generator_loss_reads_observed_road_for_mse_and_unobserved_road_for_the_adversary() -> None:
    torch.manual_seed(0)
    t = _inputs()
    disc = CellDiscriminator(TINY)
    generated = torch.rand(2, 16, 16).requires_grad_()
    losses = generator_loss(disc, t, generated, adv_weight=1.0)
    losses.total.backward()
    assert generated.grad is not None
    assert torch.all(generated.grad[t.road == 0] == 0)  # off-road is never generated
    assert torch.count_nonzero(generated.grad[t.m_real > 0]) > 0
    assert torch.count_nonzero(generated.grad[t.m_fake > 0]) > 0
    expected_mse = ((generated.detach() - t.intensity) ** 2 * t.m_real).sum() / (t.m_real.sum() + 1)
    assert torch.isclose(losses.mse, expected_mse)

    generated.grad = None
    mse_only = generator_loss(disc, t, generated, adv_weight=0.0)
    mse_only.total.backward()
    assert generated.grad is not None
    assert torch.all(generated.grad[t.m_fake > 0] == 0)  # without the adversary nothing asks about holes


def test_hole_term_supervises_hidden_observed_road() -> None:
    t = _inputs()
    hidden = t.m_real.clone()
    hidden[:, 12:, :] = 0
    generated = torch.zeros(2, 16, 16)
    losses = generator_loss(CellDiscriminator(TINY), t, generated, 0.0, t.intensity, hidden, hole_weight=2.0)
    expected = (0.3**2 * hidden).sum() / (hidden.sum() + 1)
    assert torch.isclose(losses.hole, expected)
    assert torch.isclose(losses.total, losses.mse + 2.0 * losses.hole)


def test_discriminator_loss_is_low_for_a_discriminator_that_knows_observed_from_generated() -> None:
    t = _inputs()

    class Oracle(CellDiscriminator):
        def forward(self, road: torch.Tensor, intensity: torch.Tensor) -> torch.Tensor:
            return (t.m_real * 2 - 1) * 20.0

    composed = TextureGenerator.compose(t, torch.full((2, 16, 16), 0.5))
    assert discriminator_loss(Oracle(TINY), t, composed).item() < 1e-6
    assert discriminator_loss(CellDiscriminator(TINY), t, composed).item() > 0.1


def test_a_noisy_generator_needs_noise_and_its_output_depends_on_it() -> None:
    noisy = TextureConfig(
        grid_size=16, gen_width=8, gen_depth=2, disc_width=8, disc_depth=2, max_width=16, noise_channels=2
    )
    torch.manual_seed(0)
    gen = TextureGenerator(noisy).eval()
    t = _inputs()
    with pytest.raises(ValueError, match="noise"):
        gen(t)
    a = gen(sample_noise(t, 2, torch.Generator().manual_seed(1))).detach()
    b = gen(sample_noise(t, 2, torch.Generator().manual_seed(2))).detach()
    assert not torch.allclose(a, b)
    assert sample_noise(t, 0) is t  # the paper's generator takes none


def test_seeded_noise_is_per_sample_whatever_the_batch() -> None:
    t = _inputs()
    both = seeded_noise(t, 1, [7, 8]).noise
    alone = seeded_noise(TextureInputs(t.road[1:], t.intensity[1:], t.m_real[1:], t.m_fake[1:]), 1, [8]).noise
    assert both is not None and alone is not None
    assert torch.equal(both[1], alone[0]) and not torch.equal(both[0], both[1])


def test_a_negative_noise_plane_count_is_refused() -> None:
    with pytest.raises(ValueError, match="noise_channels must be >= 0"):
        TextureConfig(grid_size=16, noise_channels=-1)
