"""Losses against slow, obviously-correct twins and closed forms."""

from __future__ import annotations

import pytest
import torch

from ndp.losses import ChamferTarget, _row_argmin, chamfer_l1, landmark_loss, landmark_penalty


def chamfer_twin(x: torch.Tensor, y: torch.Tensor, trunc_sq=None, eps: float = 1e-12) -> torch.Tensor:
    """Dense reference: every pairwise squared distance, min both ways, differentiated through."""
    sq = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)  # (N, M)
    sq_x = sq.min(dim=1).values
    sq_y = sq.min(dim=0).values
    d_x, d_y = torch.sqrt(sq_x + eps), torch.sqrt(sq_y + eps)
    if trunc_sq is not None:
        d_x = d_x * (sq_x < trunc_sq)
        d_y = d_y * (sq_y < trunc_sq)
    return d_x.mean() + d_y.mean()


@pytest.mark.parametrize("n,m", [(1, 1), (5, 3), (300, 257), (129, 640), (1000, 1500)])
def test_chamfer_matches_dense_twin_value_and_gradient(n, m):
    gen = torch.Generator().manual_seed(n + m)
    x = (torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.3 + 2.0).requires_grad_()
    y = torch.randn(m, 3, generator=gen, dtype=torch.float64) * 0.3 + 2.0
    fast = chamfer_l1(x, y)
    (g_fast,) = torch.autograd.grad(fast, x)
    slow = chamfer_twin(x, y)
    (g_slow,) = torch.autograd.grad(slow, x)
    assert abs(fast.item() - slow.item()) < 1e-12, (fast.item(), slow.item())
    assert torch.allclose(g_fast, g_slow, atol=1e-12), (g_fast - g_slow).abs().max()


def test_chamfer_float32_agrees_with_twin():
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(1500, 3, generator=gen) * 0.5
    y = torch.rand(1100, 3, generator=gen) * 0.5
    assert abs(chamfer_l1(x, y).item() - chamfer_twin(x.double(), y.double()).item()) < 1e-5


def test_chamfer_truncation_compares_squared_distance_and_keeps_denominator():
    x = torch.tensor([[0.0, 0.0, 0.0], [0.6, 0.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64)
    eps = 0.0
    assert chamfer_l1(x, y, eps=eps).item() == pytest.approx(0.3)  # (0 + 0.6)/2 + 0
    # 0.6² = 0.36 >= 0.25: dropped, although 0.6 > 0.25 would be kept by a distance threshold of 0.5² ...
    assert chamfer_l1(x, y, trunc_sq=0.25, eps=eps).item() == pytest.approx(0.0)
    # ... and kept when the squared distance is below the threshold
    assert chamfer_l1(x, y, trunc_sq=0.37, eps=eps).item() == pytest.approx(0.3)
    gen = torch.Generator().manual_seed(7)
    a = torch.randn(200, 3, generator=gen, dtype=torch.float64)
    b = torch.randn(300, 3, generator=gen, dtype=torch.float64)
    assert chamfer_l1(a, b, trunc_sq=0.05).item() == pytest.approx(chamfer_twin(a, b, 0.05).item(), abs=1e-12)


def test_chamfer_of_identical_clouds_has_finite_zero_gradient():
    y = torch.randn(50, 3, dtype=torch.float64)
    x = y.clone().requires_grad_()
    loss = chamfer_l1(x, y)
    loss.backward()
    assert loss.item() == pytest.approx(2e-6, abs=1e-9)  # 2 · sqrt(eps)
    assert torch.isfinite(x.grad).all() and x.grad.abs().max() == 0


def test_chamfer_target_reuse_and_shape_errors():
    gen = torch.Generator().manual_seed(8)
    y = torch.randn(400, 3, generator=gen)
    target = ChamferTarget(y)
    for _ in range(3):
        x = torch.randn(333, 3, generator=gen)
        assert target(x).item() == pytest.approx(chamfer_l1(x, y).item(), rel=1e-6)
    with pytest.raises(ValueError, match=r"\(0, 3\)"):
        chamfer_l1(torch.zeros(0, 3), y)
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        chamfer_l1(torch.zeros(4, 2), y)


def test_blocked_argmin_equals_argmin():
    gen = torch.Generator().manual_seed(9)
    sq = torch.rand(300, 64 * 7, generator=gen)
    sq[:, 400:] = torch.finfo(sq.dtype).max  # padding columns
    assert torch.equal(_row_argmin(sq, 64), sq.argmin(dim=1))


def test_landmark_l2_is_mean_squared_distance():
    pred = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    tgt = torch.zeros(3, 3)
    assert landmark_loss(pred, tgt).item() == pytest.approx((0 + 1 + 4) / 3)
    w = torch.tensor([1.0, 3.0, 0.0])
    assert landmark_loss(pred, tgt, w).item() == pytest.approx((3 * 1) / 4)


def test_landmark_loss_degenerate_inputs_are_finite_zero():
    empty = torch.zeros(0, 3, requires_grad=True)
    loss = landmark_loss(empty, torch.zeros(0, 3))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(loss)
    pred = torch.ones(4, 3, requires_grad=True)
    loss = landmark_loss(pred, torch.zeros(4, 3), torch.zeros(4))
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(pred.grad).all()
    with pytest.raises(ValueError):
        landmark_loss(torch.zeros(3, 3), torch.zeros(2, 3))
    with pytest.raises(ValueError):
        landmark_loss(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(2))


def _residual_gradient(kind: str, r: float, scale: float = 0.05) -> float:
    x = torch.tensor([[r, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    landmark_loss(x, torch.zeros(1, 3, dtype=torch.float64), kind=kind, scale=scale).backward()
    return float(x.grad.norm())


def test_robust_losses_bound_outlier_influence():
    s = 0.05
    radii = [0.01, 0.05, 0.2, 1.0, 5.0]
    l2 = [_residual_gradient("l2", r, s) for r in radii]
    gm = [_residual_gradient("geman_mcclure", r, s) for r in radii]
    tr = [_residual_gradient("truncated", r, s) for r in radii]
    assert l2 == pytest.approx([2 * r for r in radii])  # grows without bound
    # Geman-McClure: gradient 2 s⁴ r / (s² + r²)² peaks at r = s/√3 ≤ 3√3 s / 8 and decays
    assert max(gm) <= 3 * 3 ** 0.5 * s / 8 + 1e-12
    assert gm[-1] < gm[-2] < gm[-3] < gm[1]
    assert gm[-1] < 1e-4 * l2[-1]
    assert tr[:1] == pytest.approx(l2[:1]) and tr[2:] == [0.0, 0.0, 0.0]
    # penalties are bounded by s², and match r² near zero
    big = torch.tensor([100.0], dtype=torch.float64)
    assert landmark_penalty(big ** 2, "geman_mcclure", s).item() < s ** 2
    assert landmark_penalty(big ** 2, "truncated", s).item() == pytest.approx(s ** 2)
    tiny = torch.tensor([1e-4], dtype=torch.float64) ** 2
    assert landmark_penalty(tiny, "geman_mcclure", s).item() == pytest.approx(tiny.item(), rel=1e-5)


def test_one_outlier_moves_the_robust_optimum_less():
    """Minimise over a common translation: l2 is dragged by a far outlier, robust kernels are not."""
    gen = torch.Generator().manual_seed(10)
    src = torch.randn(20, 3, generator=gen, dtype=torch.float64)
    tgt = src + torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)
    tgt[0] += torch.tensor([5.0, 5.0, 0.0], dtype=torch.float64)
    errors = {}
    for kind in ("l2", "geman_mcclure", "truncated"):
        t = torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64, requires_grad=True)  # start at the truth
        opt = torch.optim.Adam([t], lr=0.01)
        for _ in range(300):
            opt.zero_grad()
            landmark_loss(src + t, tgt, kind=kind, scale=0.05).backward()
            opt.step()
        errors[kind] = float((t.detach() - torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)).norm())
    assert errors["l2"] > 0.2  # 5√2/20 ≈ 0.35 at its optimum
    assert errors["geman_mcclure"] < 1e-3 and errors["truncated"] < 1e-3, errors


def test_normalized_robust_penalties_closed_form():
    r = torch.tensor([0.0, 0.01, 0.02, 0.05, 1.0], dtype=torch.float64)
    s = 0.02
    gm = landmark_penalty(r.square(), "geman_mcclure", s, normalize=True)
    assert torch.allclose(gm, r.square() / (s * s + r.square()), rtol=0, atol=1e-15)
    assert gm[2] == pytest.approx(0.5) and float(gm.max()) < 1.0
    tr = landmark_penalty(r.square(), "truncated", s, normalize=True)
    assert torch.allclose(tr, torch.tensor([0.0, 0.25, 1.0, 1.0, 1.0], dtype=torch.float64))
    # normalizing is dividing by s^2; l2 is never rescaled
    for kind in ("geman_mcclure", "truncated"):
        assert torch.allclose(landmark_penalty(r.square(), kind, s, normalize=True) * s * s,
                              landmark_penalty(r.square(), kind, s))
    assert torch.equal(landmark_penalty(r.square(), "l2", s, normalize=True), r.square())
