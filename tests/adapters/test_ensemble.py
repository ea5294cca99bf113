"""LoRA ensembles: B = 0 is the generalist exactly; the batched pass equals a loop over members."""

import pytest
import torch

from r2se.adapters.ensemble import AdapterEnsemble, Specialist, ensemble_mean, merged_member
from r2se.adapters.lora import LoRAEnsembleLinear, inject, lora_layers
from r2se.config import AdapterConfig, ModelConfig
from r2se.planner.base import check_planner
from r2se.planner.model import Generalist
from tests.planner.conftest import make_obs, make_vocab

CFG = ModelConfig(d_model=32, d_ffn=64, n_decoder_layers=2, n_detection_queries=4)


def _generalist(seed=0):
    torch.manual_seed(seed)
    return Generalist(torch.tensor(make_vocab(16)), CFG).eval()


def test_zero_b_equals_generalist_exactly():
    g = _generalist()
    obs = make_obs(3)
    with torch.no_grad():
        ref = g(obs).log_probs
    ens = AdapterEnsemble(_generalist(), AdapterConfig(k=3, rank=4))
    with torch.no_grad():
        lp, _, _ = ens.members(obs)  # [K + 1, B, M]
    for k in range(1, 4):
        assert torch.equal(lp[k], lp[0]), k  # bit-identical to the generalist rows of the same pass
    # against a separate generalist forward only float32 rounding of a differently shaped GEMM differs
    assert torch.allclose(lp[0], ref, atol=1e-5, rtol=0)
    assert torch.equal(lp[1:].argmax(-1), ref.argmax(-1)[None].expand(3, -1))
    with torch.no_grad():
        assert torch.allclose(ens.generalist(obs).log_probs, ref, atol=1e-5, rtol=0)  # outside the stacked pass


@pytest.mark.parametrize("targets", [("imi_head.*", "score_head.*"), ("layers.-1.ffn.*", "imi_head.*"),
                                     ("status_to_query", "layers.*.ffn.*")], ids=["heads", "last-layer", "whole-head"])
def test_batched_forward_equals_loop_over_members(targets):
    ens = AdapterEnsemble(_generalist(), AdapterConfig(k=3, rank=4, targets=targets))
    with torch.no_grad():
        for m in lora_layers(ens.generalist):
            m.B.normal_(0, 0.5)
    obs = make_obs(2, seed=3)
    with torch.no_grad():
        lp, _, _ = ens.members(obs)
        for k in range(4):
            loop = merged_member(ens, k)(obs).log_probs
            assert torch.allclose(lp[k], loop, atol=1e-5, rtol=0), k
        assert not torch.allclose(lp[1], lp[2], atol=1e-4)  # members differ once B != 0


def test_lora_math_hand_values():
    base = torch.nn.Linear(2, 2, bias=False)
    with torch.no_grad():
        base.weight.copy_(torch.eye(2))
    layer = LoRAEnsembleLinear(base, k=1, r=2)
    with torch.no_grad():
        layer.A.copy_(torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]))
        layer.B.copy_(torch.tensor([[[2.0, 0.0], [0.0, 4.0]]]))
    x = torch.tensor([[1.0, 1.0], [1.0, 1.0]])  # row 0 the generalist, row 1 member 1
    layer.stacked = True
    y = layer(x)
    assert torch.equal(y[0], torch.tensor([1.0, 1.0]))
    assert torch.equal(y[1], torch.tensor([1.0 + 2.0 / 2, 1.0 + 4.0 / 2]))  # W x + (1/r) x A B


def test_inject_errors_and_frozen_base():
    g = _generalist()
    with pytest.raises(ValueError, match="match no nn.Linear"):
        inject(g, ("nothing.*",), 2, 2)
    ens = AdapterEnsemble(g, AdapterConfig(k=2, rank=2))
    trainable = [n for n, p in ens.named_parameters() if p.requires_grad]
    assert trainable and all(n.endswith((".A", ".B")) for n in trainable)


def test_specialist_passes_contract_and_is_mean():
    ens = AdapterEnsemble(_generalist(), AdapterConfig(k=2, rank=2))
    with torch.no_grad():
        for m in lora_layers(ens.generalist):
            m.B.normal_(0, 0.3)
    obs = make_obs(3)
    assert check_planner(Specialist(ens), obs, raise_on_failure=True).ok
    lp = torch.log(torch.tensor([[[0.5, 0.5]], [[0.9, 0.1]]]))  # K = 2, B = 1, M = 2
    assert torch.allclose(ensemble_mean(lp).exp(), torch.tensor([[0.7, 0.3]]))
