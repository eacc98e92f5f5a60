"""KL terms and output likelihoods: the properties the ELBO relies on."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

from tests.worldmodel.roads import road_dataset
from worldmodel.gaussian import LOGSIGMA_MAX, draw, gaussian_kl
from worldmodel.hvae import HierarchicalVAE
from worldmodel.likelihood import LogisticMixtureHead, build_head, discretised_logistic_logp
from worldmodel.presets import PRESETS
from worldmodel.state import partial_input, target_input


def test_kl_matches_torch_distributions_and_is_non_negative() -> None:
    gen = torch.Generator().manual_seed(0)
    mu_q, mu_p = torch.randn(1000, generator=gen), torch.randn(1000, generator=gen)
    ls_q, ls_p = torch.randn(1000, generator=gen), torch.randn(1000, generator=gen)
    ours = gaussian_kl(mu_q, ls_q, mu_p, ls_p)
    ref = kl_divergence(Normal(mu_q, ls_q.exp()), Normal(mu_p, ls_p.exp()))
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)
    assert float(ours.min()) >= 0.0


def test_kl_is_exactly_zero_for_equal_distributions() -> None:
    mu = torch.linspace(-5, 5, 101)
    ls = torch.linspace(-4, 3, 101)
    assert torch.equal(gaussian_kl(mu, ls, mu, ls), torch.zeros(101))
    # Nearly equal: tiny and still non-negative (no rounding below zero).
    assert float(gaussian_kl(mu, ls, mu, ls + 1e-7).min()) >= 0.0


def test_draw_is_reparameterised_and_scaled_by_temperature() -> None:
    mu, ls, eps = torch.tensor([1.0]), torch.tensor([np.log(2.0)]), torch.tensor([0.5])
    assert float(draw(mu, ls, eps)) == pytest.approx(2.0)
    assert float(draw(mu, ls, eps, 0.5)) == pytest.approx(1.5)


def test_draw_caps_a_runaway_scale() -> None:
    """A posterior scale that overflowed the sampled worlds to NaN (sigma ~e^13 in a fine-tuned tiny model shown
    an unfamiliar world) draws at exp(LOGSIGMA_MAX) instead; ordinary scales are untouched."""
    mu, eps = torch.zeros(3), torch.ones(3)
    ls = torch.tensor([0.0, LOGSIGMA_MAX, 200.0])
    z = draw(mu, ls, eps)
    assert torch.isfinite(z).all()
    assert z.tolist() == pytest.approx([1.0, float(np.exp(LOGSIGMA_MAX)), float(np.exp(LOGSIGMA_MAX))])


def test_discretised_logistic_sums_to_one_over_the_256_bins() -> None:
    centres = torch.linspace(-1, 1, 256)
    for mean, log_scale in [(0.0, -2.0), (0.7, -4.0), (-0.9, 0.5)]:
        lp = discretised_logistic_logp(centres, torch.full_like(centres, mean), torch.full_like(centres, log_scale))
        assert float(lp.exp().sum()) == pytest.approx(1.0, abs=2e-3)


def test_mixture_head_gives_finite_nll_and_samples_in_range() -> None:
    torch.manual_seed(0)
    head = build_head("dmol", 8, 3)
    assert isinstance(head, LogisticMixtureHead)
    with torch.no_grad():
        params = head(torch.randn(2, 8, 4, 4))
    target = torch.zeros(2, 2, 4, 4)
    nll = head.nll(params, target)
    assert nll.shape == (2, 4, 4) and torch.isfinite(nll).all() and float(nll.min()) >= 0.0
    out = head.sample(params, torch.rand(2, 3, 4, 4))
    assert out.shape == (2, 2, 4, 4) and float(out.min()) >= 0 and float(out.max()) <= 1


@pytest.mark.parametrize("likelihood", ["bernoulli-logistic", "dmol"])
def test_loss_terms_are_non_negative_and_matching_kl_vanishes_when_encoders_agree(likelihood: str) -> None:
    torch.manual_seed(0)
    config = PRESETS["tiny"].model_copy(update={"likelihood": likelihood})
    net = HierarchicalVAE(config)
    past, full, _ = road_dataset(2, seed=1)
    x_full = torch.from_numpy(target_input(full, full[:, 2] > 0.5))
    eps = [torch.randn(2, *s) for s in net.latent_shapes()]
    with torch.no_grad():
        terms = net(torch.from_numpy(partial_input(past)), x_full, eps)
    for t in (terms.nll, terms.kl_prior, terms.kl_match):
        assert t.shape == (2,) and float(t.min()) >= 0.0
    assert float(terms.kl_match.min()) > 0.0
    # Same weights in both encoders and heads, same input: q_θ = q_ψ, so KL(q_θ ‖ q_ψ) is exactly zero.
    net.partial_encoder.load_state_dict(net.oracle_encoder.state_dict())
    for block in net.decoder.blocks:
        block.partial.load_state_dict(block.oracle.state_dict())
    with torch.no_grad():
        same = net(x_full, x_full, eps)
    assert torch.equal(same.kl_match, torch.zeros(2))
    torch.testing.assert_close(same.loss, same.nll + same.kl_prior)
