"""arrl_torch._optim.Adam against torch.optim.Adam (the reference), bit for bit on the CPU."""
import pytest
import torch

from arrl_torch._optim import Adam
from arrl_torch.errors import ParameterError


def _run(make_opt, dtype, steps=60, seed=0):
    g = torch.Generator().manual_seed(seed)
    params = [torch.randn(4, 3, generator=g, dtype=dtype).requires_grad_(),
              torch.randn(5, generator=g, dtype=dtype).requires_grad_()]
    targets = [torch.randn(p.shape, generator=g, dtype=dtype) for p in params]
    opt = make_opt(params)
    for k in range(steps):
        opt.zero_grad()
        # The second parameter gets no gradient on every third step (torch then skips it).
        use = params if k % 3 else params[:1]
        loss = sum(((p - t) ** 4).sum() + torch.sin(p).sum() for p, t in zip(use, targets))
        loss.backward()
        opt.step()
    return [p.detach().clone() for p in params]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kw", [dict(lr=0.05), dict(lr=1e-3, betas=(0.5, 0.9), eps=1e-6)])
def test_adam_equals_torch_optim_bit_for_bit(dtype, kw):
    ours = _run(lambda ps: Adam(ps, **kw), dtype)
    ref = _run(lambda ps: torch.optim.Adam(ps, **kw), dtype)
    for a, b in zip(ours, ref):
        assert a.dtype == dtype
        assert torch.equal(a, b)


def test_adam_bad_arguments():
    p = torch.zeros(2, requires_grad=True)
    with pytest.raises(ParameterError, match="lr"):
        Adam([p], lr=-1.0)
    with pytest.raises(ParameterError, match="betas"):
        Adam([p], betas=(1.0, 0.9))
    with pytest.raises(ParameterError, match="empty"):
        Adam([])
