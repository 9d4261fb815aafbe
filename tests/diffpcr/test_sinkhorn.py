"""Log-domain Sinkhorn with dustbin: marginals, a dense twin, extreme logits, padding."""

from __future__ import annotations

import torch

from diffpcr.sinkhorn import Sinkhorn, log_sinkhorn


def dense_sinkhorn(logits, alpha, n_s, n_t, iters):
    """Plain (non-log) Sinkhorn on the valid block of one element: (n_s, n_t) → (n_s+1, n_t+1)."""
    z = torch.full((n_s + 1, n_t + 1), float(alpha), dtype=torch.float64)
    z[:n_s, :n_t] = logits[:n_s, :n_t]
    k = z.exp()
    c = n_s + n_t
    f64 = torch.float64
    mu = torch.cat([torch.full((n_s,), 1.0 / c, dtype=f64), torch.tensor([n_t / c], dtype=f64)])
    nu = torch.cat([torch.full((n_t,), 1.0 / c, dtype=f64), torch.tensor([n_s / c], dtype=f64)])
    a = torch.ones(n_s + 1, dtype=torch.float64)
    b = torch.ones(n_t + 1, dtype=torch.float64)
    for _ in range(iters):
        a = mu / (k @ b)
        b = nu / (k.T @ a)
    return a[:, None] * k * b[None, :] * c


def masks(n, m, ns, nt):
    sm = torch.zeros(len(ns), n, dtype=torch.bool)
    tm = torch.zeros(len(nt), m, dtype=torch.bool)
    for i, (a, b) in enumerate(zip(ns, nt)):
        sm[i, :a] = True
        tm[i, :b] = True
    return sm, tm


def test_marginals_with_many_iterations_float64():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 12, 9, generator=gen, dtype=torch.float64) * 3
    ns, nt = [12, 7, 5], [9, 9, 4]
    sm, tm = masks(12, 9, ns, nt)
    out = log_sinkhorn(logits, 0.5, sm, tm, iters=2000, keep_dustbin=True)
    for b in range(3):
        c = ns[b] + nt[b]
        p = out[b] / c
        rows, cols = p.sum(1), p.sum(0)
        assert (rows[: ns[b]] - 1.0 / c).abs().max() < 1e-5
        assert abs(float(rows[-1]) - nt[b] / c) < 1e-5
        assert (cols[: nt[b]] - 1.0 / c).abs().max() < 1e-5
        assert abs(float(cols[-1]) - ns[b] / c) < 1e-5
        assert (out[b, ns[b]:-1].abs().max() if ns[b] < 12 else 0) == 0  # padded rows carry nothing
        assert (out[b, :, nt[b]:-1].abs().max() if nt[b] < 9 else 0) == 0


def test_matches_dense_reference():
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 8, 6, generator=gen, dtype=torch.float64) * 2
    ns, nt = [8, 5], [6, 3]
    sm, tm = masks(8, 6, ns, nt)
    for iters in (0, 1, 3, 25):
        out = log_sinkhorn(logits, 1.3, sm, tm, iters=iters, keep_dustbin=True)
        for b in range(2):
            ref = dense_sinkhorn(logits[b], 1.3, ns[b], nt[b], iters)
            got = torch.cat([out[b, : ns[b]], out[b, -1:]], 0)
            got = torch.cat([got[:, : nt[b]], got[:, -1:]], 1)
            assert (got - ref).abs().max() < 1e-10, (iters, b, (got - ref).abs().max())


def test_dustbin_dropped_is_the_top_left_block():
    logits = torch.randn(1, 5, 4, dtype=torch.float64)
    full = log_sinkhorn(logits, 1.0, iters=3, keep_dustbin=True)
    part = log_sinkhorn(logits, 1.0, iters=3)
    assert part.shape == (1, 5, 4) and torch.equal(full[:, :5, :4], part)


def test_extreme_logits_stay_finite():
    gen = torch.Generator().manual_seed(2)
    for dtype in (torch.float32, torch.float64):
        logits = (torch.randint(0, 2, (2, 10, 8), generator=gen) * 2 - 1).to(dtype) * 1e4
        logits.requires_grad_(True)
        sm, tm = masks(10, 8, [10, 6], [8, 5])
        out = log_sinkhorn(logits, 1.0, sm, tm, iters=3)
        assert torch.isfinite(out).all() and out.min() >= 0 and out.max() <= 1 + 1e-4
        out.square().sum().backward()
        assert torch.isfinite(logits.grad).all()


def test_padding_respected_and_equals_cropped_problem():
    gen = torch.Generator().manual_seed(3)
    logits = torch.randn(1, 9, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    sm, tm = masks(9, 7, [6], [4])
    # −inf and garbage at padded entries change nothing
    poisoned = logits.detach().clone()
    poisoned[:, 6:, :] = float("-inf")
    poisoned[:, :, 4:] = 123.0
    out = log_sinkhorn(logits, 0.7, sm, tm, iters=3)
    out2 = log_sinkhorn(poisoned, 0.7, sm, tm, iters=3)
    crop = log_sinkhorn(logits.detach()[:, :6, :4], 0.7, iters=3)
    assert torch.equal(out[:, 6:], torch.zeros_like(out[:, 6:])) and torch.equal(out[:, :, 4:], torch.zeros_like(out[:, :, 4:]))
    assert (out[:, :6, :4] - crop).abs().max() < 1e-12
    assert (out2 - out).abs().max() < 1e-12
    out.sum().backward()
    assert torch.isfinite(logits.grad).all()
    assert (logits.grad[:, 6:] == 0).all() and (logits.grad[:, :, 4:] == 0).all()


def test_empty_element_is_all_zero():
    sm, tm = masks(4, 3, [0, 4], [3, 0])
    out = log_sinkhorn(torch.randn(2, 4, 3), 1.0, sm, tm, iters=3, keep_dustbin=True)
    assert torch.isfinite(out).all() and (out == 0).all()


def test_module_dustbin_is_learnable():
    sk = Sinkhorn(iters=3, dustbin_init=1.0)
    out = sk(torch.randn(2, 5, 4))
    out[:, :2].sum().backward()
    assert sk.dustbin.grad is not None and torch.isfinite(sk.dustbin.grad)
    assert float(sk.dustbin.detach()) == 1.0
