"""Shared by the model tests: one intra-op thread, trained-like LoRA adapters (+ their check)."""

import pytest
import torch

from edgenav.quant import add_lora, lora_layers


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: two xdist workers on two loaded cores would oversubscribe."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def perturb_lora(model: torch.nn.Module, seed: int, std: float = 0.02) -> torch.nn.Module:
    """Random LoRA B (peft starts at B = 0, where adapters change nothing and prove nothing)."""
    g = torch.Generator().manual_seed(seed)
    for _, layer in lora_layers(model):
        torch.nn.init.normal_(layer.lora_B["default"].weight, std=std, generator=g)
    return model


def test_one_thread_and_perturbed_lora_change_the_output():
    assert torch.get_num_threads() == 1
    model = add_lora(torch.nn.Sequential(torch.nn.Linear(8, 8)), r=2, alpha=4, targets=["0"])
    x = torch.randn(3, 8, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before = model(x)
        perturb_lora(model, seed=1)
        assert not torch.allclose(model(x), before)
