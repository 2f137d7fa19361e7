import math

import pytest
import torch

from lady.lit.schedules import WarmupCosineLR


def _opt(lrs=(1e-3,)):
    params = [torch.nn.Parameter(torch.zeros(1)) for _ in lrs]
    return torch.optim.AdamW([{"params": [p], "lr": lr} for p, lr in zip(params, lrs, strict=True)])


def test_warmup_then_cosine_to_floor():
    opt = _opt()
    sched = WarmupCosineLR(opt, warmup=4, total=14, min_lr=1e-5)
    lrs = []
    for _ in range(16):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    # Linear warm-up: (s + 1) / warmup of the peak.
    assert lrs[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3])
    # Half way through the cosine: the mean of peak and floor.
    assert lrs[9] == pytest.approx(1e-5 + (1e-3 - 1e-5) * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lrs[14] == pytest.approx(1e-5) and lrs[15] == pytest.approx(1e-5)
    assert all(a >= b for a, b in zip(lrs[3:], lrs[4:], strict=False))


def test_groups_keep_their_ratio():
    opt = _opt((1e-3, 5e-4))
    sched = WarmupCosineLR(opt, warmup=0, total=10, min_lr=1e-4)
    for _ in range(5):
        opt.step()
        sched.step()
    a, b = (g["lr"] for g in opt.param_groups)
    assert b / a == pytest.approx(0.5)


def test_state_dict_resumes_the_same_lr():
    opt = _opt()
    sched = WarmupCosineLR(opt, warmup=3, total=20)
    for _ in range(7):
        opt.step()
        sched.step()
    opt2 = _opt()
    sched2 = WarmupCosineLR(opt2, warmup=3, total=20)
    opt2.load_state_dict(opt.state_dict())
    sched2.load_state_dict(sched.state_dict())
    opt.step(), sched.step(), opt2.step(), sched2.step()
    assert opt2.param_groups[0]["lr"] == pytest.approx(opt.param_groups[0]["lr"])


@pytest.mark.parametrize(
    "kw", [dict(warmup=-1, total=10), dict(warmup=1, total=0), dict(warmup=1, total=5, min_lr=-1)]
)
def test_bad_arguments_raise(kw):
    with pytest.raises(ValueError, match="WarmupCosineLR"):
        WarmupCosineLR(_opt(), **kw)
