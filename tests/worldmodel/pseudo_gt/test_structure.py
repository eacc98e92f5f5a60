"""The structure model: winner-takes-all KL, shapes, mode bookkeeping and that it learns on a fixed batch."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from worldmodel.pseudo_gt.config import StructureConfig
from worldmodel.pseudo_gt.structure import StructureModel, gaussian_kl, winner_takes_all_kl

from .toy_worlds import toy_pairs

TINY = StructureConfig(grid_size=16, base_width=8, max_width=16, code_dim=32, z_dim=8, n_modes=5, prior_hidden=32)


def _numpy_kl(mu_q, lv_q, mu_p, lv_p):
    return 0.5 * np.sum(lv_p - lv_q + (np.exp(lv_q) + (mu_q - mu_p) ** 2) / np.exp(lv_p) - 1.0, axis=-1)


def test_gaussian_kl_is_zero_for_equal_and_matches_the_closed_form() -> None:
    g = torch.Generator().manual_seed(0)
    mu, lv = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    assert torch.allclose(gaussian_kl(mu, lv, mu, lv), torch.zeros(4), atol=1e-6)
    mu2, lv2 = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    expected = _numpy_kl(mu.numpy(), lv.numpy(), mu2.numpy(), lv2.numpy())
    assert np.allclose(gaussian_kl(mu, lv, mu2, lv2).numpy(), expected, rtol=1e-5)


def test_winner_takes_all_gives_the_gradient_to_the_minimum_kl_mode_only() -> None:
    g = torch.Generator().manual_seed(1)
    b, k, z = 6, 10, 32
    mu_q, lv_q = torch.randn(b, z, generator=g), 0.3 * torch.randn(b, z, generator=g)
    mu_p = torch.randn(b, k, z, generator=g).requires_grad_()
    lv_p = (0.3 * torch.randn(b, k, z, generator=g)).requires_grad_()
    kl, winner = winner_takes_all_kl(mu_q, lv_q, mu_p, lv_p)
    kl.sum().backward()
    expected_kl = _numpy_kl(mu_q.numpy()[:, None], lv_q.numpy()[:, None], mu_p.detach().numpy(), lv_p.detach().numpy())
    assert winner.tolist() == expected_kl.argmin(axis=1).tolist()
    assert np.allclose(kl.detach().numpy(), expected_kl.min(axis=1), rtol=1e-5)
    assert mu_p.grad is not None and lv_p.grad is not None
    for i in range(b):
        for mode in range(k):
            grad_norm = mu_p.grad[i, mode].abs().sum() + lv_p.grad[i, mode].abs().sum()
            assert (grad_norm > 0) == (mode == int(winner[i])), (i, mode)


def test_inside_the_model_the_prior_receives_gradient_only_at_each_samples_winner() -> None:
    torch.manual_seed(0)
    model = StructureModel(TINY).train()
    x_past, x_full, _ = toy_pairs(4, 16, seed=0)
    captured: list[torch.Tensor] = []

    def keep(_module, _inp, out):
        out.retain_grad()
        captured.append(out)

    handle = model.prior.register_forward_hook(keep)
    losses = model.losses(torch.from_numpy(x_past), torch.from_numpy(x_full), torch.Generator().manual_seed(0))
    handle.remove()
    losses.total.backward()
    grad = captured[0].grad  # (B, K, 2Z): the reconstruction does not read the prior, only the KL does
    assert grad is not None
    per_mode = grad.abs().sum(-1)
    for i, w in enumerate(losses.winners.tolist()):
        assert per_mode[i, w] > 0
        assert torch.count_nonzero(per_mode[i]) == 1
    assert int(model.get_buffer("mode_wins").sum()) == 4


def test_mode_wins_count_in_training_only_and_pick_the_inference_mode() -> None:
    model = StructureModel(TINY)
    x_past, x_full, _ = toy_pairs(3, 16, seed=1)
    model.eval()
    with torch.no_grad():
        model.losses(torch.from_numpy(x_past), torch.from_numpy(x_full))
    assert int(model.get_buffer("mode_wins").sum()) == 0 and model.default_mode() == 0
    model.get_buffer("mode_wins")[3] = 7
    assert model.default_mode() == 3


def test_two_partial_views_share_one_full_state() -> None:
    model = StructureModel(TINY).train()
    x_past, x_full, _ = toy_pairs(2, 16, seed=2)
    past, full = torch.from_numpy(x_past), torch.from_numpy(x_full)
    losses = model.losses(torch.cat([past, past]), full)
    assert losses.winners.shape == (4,)
    with pytest.raises(ValueError, match="whole number"):
        model.losses(torch.cat([past, past, past]), torch.cat([full, full]))


def test_predict_gives_road_probabilities_on_the_grid_and_refuses_unknown_modes() -> None:
    model = StructureModel(TINY).eval()
    _, x_full, _ = toy_pairs(3, 16, seed=3)
    prob = model.predict(torch.from_numpy(x_full), mode=2)
    assert prob.shape == (3, 16, 16)
    assert float(prob.min()) >= 0 and float(prob.max()) <= 1
    with pytest.raises(ValueError, match="mode"):
        model.predict(torch.from_numpy(x_full), mode=5)


@pytest.mark.parametrize("skips", [False, True])
def test_a_fixed_batch_is_learned(skips: bool) -> None:
    torch.manual_seed(0)
    cfg = StructureConfig(**{**TINY.__dict__, "skips": skips})
    model = StructureModel(cfg).train()
    x_past, x_full, _ = toy_pairs(8, 16, seed=4)
    past, full = torch.from_numpy(x_past), torch.from_numpy(x_full)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first: float | None = None
    for _ in range(40):
        losses = model.losses(past, full, torch.Generator().manual_seed(0))
        opt.zero_grad()
        losses.total.backward()
        opt.step()
        first = first if first is not None else losses.reconstruction.item()
    assert first is not None and losses.reconstruction.item() < 0.5 * first


def test_mode_losses_score_each_mode_on_the_cells_only_the_future_saw() -> None:
    torch.manual_seed(0)
    model = StructureModel(TINY).eval()
    x_past, x_full, _ = toy_pairs(4, 16, seed=3)
    past, full = torch.from_numpy(x_past), torch.from_numpy(x_full)
    sums, cells = model.mode_losses(past, full)
    road, seen_full, seen_past = x_full[:, 0], x_full[:, 2] > 0.5, x_past[:, 2] > 0.5
    where = seen_full & ~seen_past & ((road > 0.75) | (road < 0.25))
    assert int(cells) == int(where.sum()) > 0
    for k in range(TINY.n_modes):
        p = model.predict(past, mode=k).numpy().clip(1e-6, 1 - 1e-6)[where]
        t = road[where] > 0.75
        expected = -(t * np.log(p) + (~t) * np.log(1 - p)).sum()
        assert float(sums[k]) == pytest.approx(float(expected), rel=1e-4)
