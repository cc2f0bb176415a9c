"""bfloat16 autocast of the MLPs: same model, float32 outputs, close numbers, clear errors."""
import pytest
import torch

from mbac_dssm.modules import MultiLevelDVBF, WorldModelConfig
from mbac_dssm.modules.networks import (MLP, native_bfloat16, resolve_precision,
                                        set_mlp_precision)


def test_bfloat16_mlps_keep_float32_weights_and_outputs_and_match_float32_closely():
    torch.manual_seed(0)
    config = WorldModelConfig(obs_shape=(2,), d_y=8, d_z=4)
    exact = MultiLevelDVBF(config)
    fast = MultiLevelDVBF(WorldModelConfig(**{**config.as_dict(), "mlp_precision": "bfloat16"}))
    fast.load_state_dict(exact.state_dict())
    assert all(isinstance(m, MLP) and m.precision == "bfloat16" for m in fast.modules()
               if isinstance(m, MLP))
    x, u = torch.randn(4, 12, 2), torch.rand(4, 12, 1) * 2 - 1
    a = exact.filter(x, u, sample_latents=False)
    b = fast.filter(x, u, sample_latents=False)
    assert b.z_loc.dtype == torch.float32 and b.y_scale.dtype == torch.float32
    assert all(p.dtype == torch.float32 for p in fast.parameters())
    # bfloat16 keeps 8 bits of mantissa: ~1 % relative error through a few layers
    torch.testing.assert_close(b.z_loc, a.z_loc, atol=0.05, rtol=0.05)
    terms = fast.elbo_terms(x, u, sample_latents=False)
    (terms.rec + terms.kl_z + terms.kl_y).backward()
    grads = [p.grad for p in fast.parameters()]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all()
               for g in grads)
    ref = exact.elbo_terms(x, u, sample_latents=False)
    assert terms.rec.item() == pytest.approx(ref.rec.item(), rel=0.05, abs=0.05)


def test_precision_choices_are_checked_and_auto_follows_the_hardware():
    assert resolve_precision("auto", "cpu") == ("bfloat16" if native_bfloat16() else "float32")
    assert resolve_precision("auto", "cuda") == "bfloat16"
    assert resolve_precision("float32", "cpu") == "float32"
    with pytest.raises(ValueError, match="unknown precision 'half'"):
        resolve_precision("half")
    with pytest.raises(ValueError, match="unknown precision"):
        set_mlp_precision(torch.nn.Linear(2, 2), "fp8")


def test_adam_takes_the_fused_kernel_and_makes_torchs_default_update():
    from mbac_dssm.agents.world_model_training import adam

    torch.manual_seed(0)
    nets = [torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 2))
            for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    groups = [{"params": list(nets[0][0].parameters()), "lr": 1e-2},
              {"params": list(nets[0][2].parameters()), "lr": 3e-3}]
    fused = adam(groups)
    plain = torch.optim.Adam([{"params": list(nets[1][0].parameters()), "lr": 1e-2},
                              {"params": list(nets[1][2].parameters()), "lr": 3e-3}])
    assert all(g["fused"] for g in fused.param_groups) and not plain.param_groups[0]["fused"]
    x, y = torch.randn(32, 5), torch.randn(32, 2)
    for _ in range(20):
        for net, opt in zip(nets, (fused, plain)):
            opt.zero_grad()
            torch.nn.functional.mse_loss(net(x), y).backward()
            opt.step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(nets[0][0].weight, nets[0][0].weight.new_zeros(7, 5))
    integer = torch.nn.Parameter(torch.zeros(3, dtype=torch.int64), requires_grad=False)
    assert not adam([integer]).param_groups[0]["fused"]  # falls back where fusing cannot
