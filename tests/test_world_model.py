"""The multi-level fusion DVBF: shapes, the fusion filter, prediction, imagination, report, ψ,
named returns, TorchRL faces."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from mbac_dssm.modules import PSI_MODULES, MultiLevelDVBF, WorldModelConfig
from mbac_dssm.modules.distributions import product_of_gaussians
from mbac_dssm.objectives import REWO, DVBFLoss


def small(obs_shape=(2,), **kw):
    return MultiLevelDVBF(WorldModelConfig(obs_shape=obs_shape, **kw))


@pytest.mark.parametrize("obs_shape", [(3,), (3, 32, 32), (3, 64, 64)])
def test_filter_gives_posteriors_for_every_step(obs_shape):
    wm = small(obs_shape, d_y=8, d_z=6)
    x = (torch.randint(0, 256, (2, 7, *obs_shape), dtype=torch.uint8) if len(obs_shape) == 3
         else torch.randn(2, 7, *obs_shape))
    out = wm.filter(x, torch.rand(2, 7, 1))
    assert out.y.shape == (2, 7, 8) and out.z.shape == out.z_loc.shape == (2, 7, 6)
    assert (out.z_scale > 0).all() and (out.y_loc.abs() <= 1).all()  # Tanh on the y mean
    assert torch.equal(out.prior_loc[:, 0], torch.zeros(2, 6))  # N(0, I) at t = 1
    assert wm.decode(out.z).shape == (2, 7, *obs_shape)


def test_the_filter_fuses_measurement_and_transition_by_precision():
    wm = small()
    x, u = torch.randn(3, 5, 2), torch.rand(3, 5, 1)
    out = wm.filter(x, u, sample_latents=False)
    meas_loc, meas_scale = wm.z_encoder(out.y)
    for t in range(1, 5):
        p_loc, p_scale = wm.transition(out.z[:, t - 1], u[:, t - 1])
        torch.testing.assert_close(out.prior_loc[:, t], p_loc)
        loc, scale = product_of_gaussians(meas_loc[:, t], meas_scale[:, t], p_loc, p_scale)
        torch.testing.assert_close(out.z_loc[:, t], loc)
        torch.testing.assert_close(out.z_scale[:, t], scale)
    init_loc, _ = wm.initial_net(out.y[:, :3].flatten(-2))
    torch.testing.assert_close(out.z_loc[:, 0], init_loc)


def test_predict_filters_the_context_then_rolls_the_transition_mean_open_loop():
    wm = small()
    x, u = torch.randn(2, 12, 2), torch.rand(2, 12, 1)
    pred = wm.predict(x, u, context=3)
    assert pred.shape == (2, 9, 2)
    z = wm.filter(x[:, :3], u[:, :3], sample_latents=False).z_loc[:, -1]
    for t in range(9):
        z = wm.transition(z, u[:, 2 + t])[0]
        torch.testing.assert_close(pred[:, t], wm.decode(z))
    # the future observations are not read: changing them changes nothing
    x2 = x.clone()
    x2[:, 3:] = 100.0
    torch.testing.assert_close(wm.predict(x2, u, context=3), pred)


def test_imagine_rolls_the_transition_under_a_closed_loop_policy():
    wm = small(d_z=4)
    z0 = torch.randn(3, 4)
    policy = lambda z: torch.tanh(z[..., :1])  # noqa: E731
    out = wm.imagine(z0, policy, horizon=6, sample_next=False)
    assert out.z.shape == (3, 7, 4) and out.action.shape == (3, 6, 1)
    z = z0
    for t in range(6):
        torch.testing.assert_close(out.action[:, t], policy(z))
        z = wm.transition(z, policy(z))[0]
        torch.testing.assert_close(out.z[:, t + 1], z)
    torch.testing.assert_close(out.z[:, 0], z0)
    drawn = wm.imagine(z0, policy, horizon=6)  # sampling: a different, noisy future
    assert not torch.allclose(drawn.z[:, 1:], out.z[:, 1:])


def test_report_puts_the_truth_beside_open_loop_predictions_and_their_error():
    wm = small()
    x, u = torch.randn(2, 10, 2), torch.rand(2, 10, 1)
    rep = wm.report(x, u, context=3)
    torch.testing.assert_close(rep.prediction, wm.predict(x, u, context=3))
    torch.testing.assert_close(rep.truth, x[:, 3:])
    torch.testing.assert_close(rep.error, rep.prediction - rep.truth)
    frames = small((3, 32, 32), conv_channels=(8, 8, 8))
    x = torch.randint(0, 256, (1, 6, 3, 32, 32), dtype=torch.uint8)
    rep = frames.report(x, torch.rand(1, 6, 1))
    assert rep.truth.shape == rep.prediction.shape == (1, 3, 3, 32, 32)
    assert rep.truth.dtype == torch.float32 and rep.truth.max() <= 1.0  # frames in [0, 1]


def test_every_multi_tensor_return_is_named():
    wm = small(d_z=4)
    x, u = torch.randn(2, 5, 2), torch.rand(2, 5, 1)
    step = wm.transition_step(torch.randn(2, 4), u[:, 0], sample_next=False)
    torch.testing.assert_close(step.z, step.loc)  # the mean when not sampling
    assert step[0] is step.z  # old callers that took [0] still work
    y = wm.encode(x)
    assert y.loc.shape == y.scale.shape == (2, 5, 8)
    assert wm.initial_state(y.loc).loc.shape == (2, 4)
    assert wm.filter_y(y.loc, u).prior_scale.shape == (2, 5, 4)
    assert wm.fuse(y.loc[:, 1], torch.randn(2, 4), u[:, 0]).scale.shape == (2, 4)
    elbo = wm.elbo(x, u, sample_latents=False)
    assert elbo.z.shape == (2, 5, 4)
    assert wm.elbo_terms(x, u, sample_latents=False) == elbo.terms
    terms, z = wm.elbo_terms(x, u, sample_latents=False, return_latents=True)  # old callers
    torch.testing.assert_close(z, elbo.z)


def test_transition_face_follows_the_exploration_type_and_its_latent_key():
    wm = small(d_z=4)
    face = wm.transition_module("s")
    td = TensorDict(s=torch.randn(5, 4), action=torch.rand(5, 1), batch_size=[5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mean = face(td.clone())
    torch.testing.assert_close(mean["next", "s"], mean["next", "s_loc"])
    with set_exploration_type(ExplorationType.RANDOM):
        draw = face(td.clone())
    assert not torch.allclose(draw["next", "s"], draw["next", "s_loc"])
    assert not torch.allclose(face(td.clone())["next", "s"], mean["next", "s"])  # default: draw


def test_psi_is_the_z_encoder_transition_and_initial_network():
    wm = small()
    psi = dict(wm.psi_named_parameters())
    task = dict(wm.task_named_parameters())
    assert {n.split(".")[0] for n in psi} == set(PSI_MODULES)
    assert {n.split(".")[0] for n in task} == {"y_encoder", "x_decoder", "y_decoder"}
    assert len(psi) + len(task) == len(list(wm.parameters()))


def test_elbo_terms_are_finite_scalars_and_backpropagate_into_psi():
    wm = small()
    terms = wm.elbo_terms(torch.randn(4, 6, 2), torch.rand(4, 6, 1))
    assert terms.rec_meas is None  # only when asked for
    assert all(t.dim() == 0 and torch.isfinite(t) for t in terms[:3])
    terms.rec.backward()  # the reconstruction goes through z: ψ gets gradient
    assert all(p.grad is not None and p.grad.abs().sum() > 0
               for n, p in wm.psi_named_parameters() if "initial_net" in n or "z_encoder" in n)


def test_tensordict_faces_write_their_documented_keys():
    wm = small(d_z=4)
    td = TensorDict(observation=torch.randn(3, 6, 2), action=torch.rand(3, 6, 1),
                    batch_size=[3, 6])
    wm.filter_module()(td)
    assert td["posterior", "z"].shape == (3, 6, 4) and td["prior", "z_scale"].shape == (3, 6, 4)
    step = wm.transition_module()(TensorDict(z=torch.randn(5, 4), action=torch.rand(5, 1),
                                             batch_size=[5]))
    assert step["next", "z"].shape == (5, 4)
    rec = wm.decoder_module()(TensorDict(z=torch.randn(5, 4), batch_size=[5]))
    assert rec["reconstruction", "observation"].shape == (5, 2)


def test_dvbf_loss_weights_terms_by_rewo_phase_and_honours_set_keys():
    wm = small()
    loss = DVBFLoss(wm, REWO(zeta_rec=1e9, lambda_init=7.0))
    td = TensorDict(obs=torch.randn(4, 6, 2), act=torch.rand(4, 6, 1), batch_size=[4, 6])
    loss.set_keys(observation="obs", action="act")
    out = loss(td)
    assert out["loss_kl_z"] == 0 and out["loss_kl_y"] == 0 and out["initial_phase"]
    torch.testing.assert_close(out["loss_rec"].detach(), out["rec"])
    assert loss.update_constraints(out)  # ζ huge: the first update switches
    out = loss(td)
    assert not out["initial_phase"] and out["lambda_rec"] == 7.0
    torch.testing.assert_close(out["loss_kl_z"].detach(), out["kl_z"])
    torch.testing.assert_close(out["loss_rec"].detach(), 7.0 * out["rec"])
    with pytest.raises(ValueError, match="accepted"):
        loss.set_keys(pixels="pixels")
    assert "rewo.rec.value" in loss.state_dict()
    assert DVBFLoss(small((3, 32, 32)), REWO(1.0)).tensor_keys.observation == "pixels"


def test_bfloat16_conv_precision_matches_float32_closely_and_keeps_float32_outputs():
    torch.manual_seed(0)
    config = WorldModelConfig(obs_shape=(3, 32, 32), d_y=6, d_z=3, conv_channels=(8, 16, 32))
    exact = MultiLevelDVBF(config)
    fast = MultiLevelDVBF(WorldModelConfig(**{**config.as_dict(), "conv_precision": "bfloat16"}))
    fast.load_state_dict(exact.state_dict())
    x = torch.randint(0, 256, (2, 5, 3, 32, 32), dtype=torch.uint8)
    y_exact, _ = exact.encode(x)
    y_fast, _ = fast.encode(x)
    assert y_fast.dtype == torch.float32 and fast.x_decoder(y_fast).dtype == torch.float32
    # bfloat16 keeps 8 mantissa bits: agreement to ~1 % of the activations' scale
    assert (y_fast - y_exact).abs().max() < 0.02 * y_exact.abs().max() + 1e-3
    frame_exact, frame_fast = exact.x_decoder(y_exact), fast.x_decoder(y_exact)
    assert (frame_fast - frame_exact).abs().max() < 0.02 * frame_exact.abs().max() + 1e-3
    with pytest.raises(ValueError, match="float32"):
        MultiLevelDVBF(WorldModelConfig(**{**config.as_dict(), "conv_precision": "half"}))


def test_frame_encoder_norm_keeps_y_off_the_tanh_bounds_where_the_plain_head_saturates():
    """The head's weights blown up (as a few huge early steps leave them): the thesis' head
    gives every frame y at the Tanh bounds, one y for all frames; the LayerNorm head keeps y
    telling the frames apart."""
    torch.manual_seed(0)
    config = WorldModelConfig(obs_shape=(3, 32, 32), d_y=8, d_z=3, conv_channels=(8, 16, 32))
    plain = MultiLevelDVBF(config)
    normed = MultiLevelDVBF(WorldModelConfig(**{**config.as_dict(), "frame_encoder_norm": True}))
    x = torch.randint(0, 256, (4, 8, 3, 32, 32), dtype=torch.uint8)
    for wm in (plain, normed):
        with torch.no_grad():
            wm.y_encoder.head.weight.mul_(1e3)
            wm.y_encoder.head.bias.fill_(50.0)  # every pre-activation pushed one way
    y_plain, _ = plain.encode(x)
    y_normed, _ = normed.encode(x)
    saturated = lambda y: float((y.abs() > 0.99).float().mean())  # noqa: E731
    assert saturated(y_plain) == 1.0 and y_plain.flatten(0, 1).std(0).max() < 1e-3
    assert saturated(y_normed) < 0.5 and y_normed.flatten(0, 1).std(0).mean() > 0.1
    assert "y_encoder.norm.weight" in normed.state_dict()
    assert "y_encoder.norm.weight" not in plain.state_dict()  # the thesis' head: old checkpoints


def test_auto_conv_precision_is_bfloat16_only_on_a_cpu_with_native_support():
    from mbac_dssm.modules.networks import resolve_conv_precision

    native = torch.cpu._is_avx512_bf16_supported()
    assert resolve_conv_precision("auto", "cpu") == ("bfloat16" if native else "float32")
    assert resolve_conv_precision("auto", "cuda") == "float32"
    assert resolve_conv_precision("bfloat16", "cpu") == "bfloat16"
    with pytest.raises(ValueError, match="auto"):
        resolve_conv_precision("float16", "cpu")


def test_pendulum_model_accuracy_counts_true_exits_and_bins_errors_by_band():
    from mbac_dssm.evaluation.metrics import pendulum_action_effect, pendulum_model_accuracy

    torch.manual_seed(0)
    wm = small(d_y=4, d_z=3)
    length, horizon = 40, 5
    theta = torch.deg2rad(torch.linspace(0.0, 39.0, length))  # 1° per decision, away from up
    td = TensorDict(observation=torch.stack([theta.cos(), theta.sin()], -1),
                    z=torch.randn(length, 3), action=torch.rand(length, 1) * 2 - 1,
                    batch_size=[length])
    rows = pendulum_model_accuracy(wm, [td], horizon=horizon, exit_deg=12.0)
    assert sum(r["n"] for r in rows) == length
    band = rows[-1]  # cos θ ≥ 0.99: θ < 8.1°, decisions 0..8
    assert band["n"] == 9
    # the truth leaves 12° (θ_13 = 13°) within 5 decisions from t = 8 on: only t = 8 in the band
    assert band["exits"] == 1 and 0 <= band["exits_predicted"] <= 1
    swing = rows[0]  # cos θ < 0.97 (θ > 14.1°): every start t = 15..34 exits (already out)
    assert swing["exits"] == length - horizon - 15
    with torch.no_grad():
        xh = wm.decode(td["z"])
    err = torch.rad2deg(torch.remainder(torch.atan2(xh[:, 1], xh[:, 0]) - theta + torch.pi,
                                        2 * torch.pi) - torch.pi).abs()
    assert band["angle_err"] == pytest.approx(float(err[:9].mean()), rel=1e-5)
    assert all(abs(r["action_effect"]) < 180 for r in rows)
    # the motor from upright at rest: torque +1 against -1 turns the pole apart, and more the
    # longer it pushes (about t² early on)
    one, three = pendulum_action_effect(1, 4), pendulum_action_effect(3, 4)
    assert 0 < one < three and 10 < three < 15 and three / one > 4
    with pytest.raises(ValueError, match="more than 5 decisions"):
        pendulum_model_accuracy(wm, [td[:5]], horizon=horizon)


def test_latent_alignment_is_one_for_the_base_itself_and_low_for_a_foreign_latent_space():
    from mbac_dssm.envs import make_env
    from mbac_dssm.evaluation.metrics import latent_alignment

    env = make_env("pendulum-state", max_steps=30, seed=0, reset_mode="random")
    episodes = torch.stack([env.rollout(30) for _ in range(3)])
    env.close()
    base = small(d_y=4, d_z=3)
    same = latent_alignment(base, base, episodes, "observation")
    assert same["identity_r2"] == pytest.approx(1.0) and same["linear_r2"] == pytest.approx(1.0)
    assert same["angle_err"] == pytest.approx(same["base_angle_err"])
    foreign = latent_alignment(small(d_y=4, d_z=3), base, episodes, "observation")
    assert foreign["identity_r2"] < 0.5 and foreign["linear_r2"] <= 1.0
    assert same["y_saturation"] < 0.1
    saturated = small(d_y=4, d_z=3)
    with torch.no_grad():  # a y-encoder head driven far past the Tanh's bounds
        saturated.y_encoder.net[-1].weight.mul_(100.0)
        saturated.y_encoder.net[-1].bias[:4].fill_(50.0)
    assert latent_alignment(saturated, base, episodes, "observation")["y_saturation"] > 0.9


def test_measurement_reconstruction_skips_the_fusion_and_the_transition():
    wm = small(d_y=4, d_z=3)
    x, u = torch.randn(4, 6, 2), torch.rand(4, 6, 1)
    terms = wm.elbo(x, u, sample_latents=False, measurement_rec=True).terms
    assert terms.rec == wm.elbo(x, u, sample_latents=False).terms.rec  # the bound is unchanged
    # by hand: x -> y (mean) -> q_meas(z | y) mean -> y-decoder mean -> x-decoder, Gaussian NLL
    z = wm.z_encoder(wm.encode(x).loc)[0]
    x_hat = wm.x_decoder(wm.y_decoder(z)[0])
    sigma = wm.config.obs_scale
    nll = (0.5 * ((x - x_hat) / sigma) ** 2 + torch.log(torch.tensor(sigma))
           + 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1).mean()
    torch.testing.assert_close(terms.rec_meas, nll)
    terms.rec_meas.backward()  # neither the transition nor the initial network takes part
    assert all(p.grad is None for n, p in wm.named_parameters()
               if n.split(".")[0] in ("transition", "initial_net"))
    assert all(p.grad is not None for p in wm.y_encoder.parameters())


def test_measurement_draws_reconstruct_through_a_draw_of_q_meas_and_teach_its_scale():
    """With measurement_draws the measurement's reconstruction goes through z = μ_meas + σ_meas ε
    (y still its mean), so σ_meas gets a gradient; through the means it gets none, and the
    bound's own terms are the same either way."""
    wm = small(d_y=4, d_z=3)
    x, u = torch.randn(4, 6, 2), torch.rand(4, 6, 1)
    torch.manual_seed(1)
    terms = wm.elbo(x, u, sample_latents=False, measurement_rec=True,
                    measurement_draws=True).terms
    assert terms.rec == wm.elbo(x, u, sample_latents=False).terms.rec
    m_loc, m_scale = wm.z_encoder(wm.encode(x).loc)
    torch.manual_seed(1)  # the filter takes means: the measurement's is the first draw
    x_hat = wm.x_decoder(wm.y_decoder(m_loc + m_scale * torch.randn_like(m_loc))[0])
    sigma = wm.config.obs_scale
    nll = (0.5 * ((x - x_hat) / sigma) ** 2 + torch.log(torch.tensor(sigma))
           + 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1).mean()
    torch.testing.assert_close(terms.rec_meas, nll)

    def scale_head_grad(draws: bool) -> float:
        wm.zero_grad()
        wm.elbo(x, u, sample_latents=False, measurement_rec=True,
                measurement_draws=draws).terms.rec_meas.backward()
        head = wm.z_encoder.net[-1]  # rows d_z: give the raw scale
        return float(head.weight.grad[3:].abs().sum() + head.bias.grad[3:].abs().sum())

    assert scale_head_grad(False) == 0.0 and scale_head_grad(True) > 0.0


def test_a_sharp_transition_starves_the_frame_encoder_and_the_measurement_path_feeds_it():
    # the curriculum's pixel stage: the base's frozen transition (σ ≈ 0.01) fused with a fresh,
    # vague measurement (σ ≈ 1) leaves the y-encoder a sliver of the gradient
    torch.manual_seed(0)
    wm = small(d_y=4, d_z=3)
    with torch.no_grad():
        wm.transition.net[-1].bias[3:].fill_(-8.0)
        wm.z_encoder.net[-1].bias[3:].fill_(2.0)
    x, u = torch.randn(8, 12, 2), torch.rand(8, 12, 1)
    out = wm.filter(x, u, sample_latents=False)
    assert (out.prior_scale[:, 1:] < 0.01).all() and (wm.z_encoder(out.y)[1] > 1).all()

    def encoder_grad(measurement):
        wm.zero_grad()
        terms = wm.elbo(x, u, sample_latents=False, measurement_rec=measurement).terms
        (terms.rec + (terms.rec_meas if measurement else 0)).backward()
        return torch.cat([p.grad.flatten() for p in wm.y_encoder.parameters()]).norm()

    assert encoder_grad(True) > 3 * encoder_grad(False)  # 5× here


def test_the_filter_scale_floor_widens_the_fusions_prior_in_quadrature_and_not_imagination():
    torch.manual_seed(0)
    sharp = small(d_y=4, d_z=3)
    with torch.no_grad():  # a sharp base transition (σ ≈ 3e-4) beside a vague measurement
        sharp.transition.net[-1].bias[3:].fill_(-8.0)
        sharp.z_encoder.net[-1].bias[3:].fill_(2.0)
    floored = small(d_y=4, d_z=3, filter_scale_floor=0.5)
    floored.load_state_dict(sharp.state_dict())
    x, u = torch.randn(4, 6, 2), torch.rand(4, 6, 1)
    out, wide = (m.filter(x, u, sample_latents=False) for m in (sharp, floored))
    meas_loc, meas_scale = floored.z_encoder(wide.y)
    for t in range(1, 6):  # the fusion and KL_z's prior: sqrt(σ² + σ_f²) about the same mean
        p_loc, p_scale = floored.transition(wide.z[:, t - 1], u[:, t - 1])
        torch.testing.assert_close(wide.prior_loc[:, t], p_loc)
        torch.testing.assert_close(wide.prior_scale[:, t], (p_scale ** 2 + 0.25).sqrt())
        loc, scale = product_of_gaussians(meas_loc[:, t], meas_scale[:, t], p_loc,
                                          (p_scale ** 2 + 0.25).sqrt())
        torch.testing.assert_close(wide.z_loc[:, t], loc)
        torch.testing.assert_close(floored.fuse(wide.y[:, t], wide.z[:, t - 1], u[:, t - 1]).loc,
                                   loc)
    share = lambda o: (o.prior_scale ** 2 / (o.prior_scale ** 2 + meas_scale ** 2))[:, 1:]
    assert share(out).max() < 1e-4 and share(wide).min() > 0.005  # the measurement counts again
    z0 = torch.randn(4, 3)  # imagination keeps the transition's own scale
    step, own = floored.transition_step(z0, u[:, 0]), sharp.transition_step(z0, u[:, 0])
    torch.testing.assert_close(step.scale, own.scale)
    with pytest.raises(ValueError, match="filter_scale_floor"):
        small(filter_scale_floor=-0.1)


def test_the_action_gain_scales_what_the_transition_reads_and_learns_a_weaker_motor():
    plain = small(d_z=3)
    assert plain.log_action_gain is None and plain.action_gain() is None
    wm = small(d_z=3, action_gain=True)
    wm.load_state_dict({**plain.state_dict(), "log_action_gain": torch.zeros(1)})
    names = dict(wm.task_named_parameters())
    assert "log_action_gain" in names and "log_action_gain" not in dict(wm.psi_named_parameters())
    z, u = torch.randn(64, 3), torch.rand(64, 1) * 2 - 1
    assert torch.equal(wm.latent_transition(z, u)[0], plain.transition(z, u)[0])  # g = 1 at start
    with torch.no_grad():
        wm.log_action_gain.fill_(torch.log(torch.tensor(0.5)))
    for a, b in zip(wm.latent_transition(z, u), plain.transition(z, 0.5 * u)):
        torch.testing.assert_close(a, b)
    assert torch.equal(wm.transition_step(z, u, sample_next=False).loc,
                       wm.latent_transition(z, u)[0])  # imagination reads the gain too
    # a heavier body: the same transition driven by half the torque. With the transition frozen,
    # maximising the likelihood of its next states recovers g = 0.5 from g = 1.
    with torch.no_grad():
        z_next = plain.transition_step(z, 0.5 * u, sample_next=False).loc
        wm.log_action_gain.zero_()
    wm.transition.requires_grad_(False)
    opt = torch.optim.Adam([wm.log_action_gain], lr=0.05)
    for _ in range(300):
        loc, scale = wm.latent_transition(z, u)
        nll = (((z_next - loc) / scale) ** 2).mean()
        opt.zero_grad(), nll.backward(), opt.step()
    assert abs(float(wm.action_gain()) - 0.5) < 0.02


def test_load_task_parts_copies_the_frame_encoder_and_decoders_but_not_the_gain_or_psi():
    from mbac_dssm.agents.transfer import TransferMismatchError, load_task_parts

    pixels = dict(obs_shape=(3, 32, 32), d_y=6, d_z=3, conv_channels=(8, 8, 8), action_dim=1)
    base = MultiLevelDVBF(WorldModelConfig(**pixels))
    target = MultiLevelDVBF(WorldModelConfig(**pixels, action_gain=True))
    with torch.no_grad():
        target.log_action_gain.fill_(-0.7)
    psi_before = {n: p.clone() for n, p in target.psi_named_parameters()}
    copied = load_task_parts(target, base.state_dict())
    assert copied and {n.split(".", 1)[0] for n in copied} == {"y_encoder", "x_decoder",
                                                               "y_decoder"}
    own, given = dict(target.named_parameters()), dict(base.named_parameters())
    assert all(torch.equal(own[n], given[n]) for n in copied)
    assert float(target.log_action_gain) == pytest.approx(-0.7)  # the target's body
    assert all(torch.equal(p, psi_before[n]) for n, p in target.psi_named_parameters())
    state = small((2,), d_y=6, d_z=3)  # another observation kind
    with pytest.raises(TransferMismatchError, match="same observations"):
        load_task_parts(target, state.state_dict())


def test_with_action_gain_copies_the_model_and_drives_its_transition_with_the_gain():
    from mbac_dssm.agents.transfer import with_action_gain

    base = small((2,), d_y=4, d_z=3, action_dim=1).eval()
    z, u = torch.randn(5, 3), torch.rand(5, 1) * 2 - 1
    same = with_action_gain(base, torch.ones(1))
    assert torch.allclose(same.latent_transition(z, u)[0], base.latent_transition(z, u)[0])
    half = with_action_gain(base, torch.full((1,), 0.5))
    assert torch.allclose(half.latent_transition(z, u)[0], base.latent_transition(z, 0.5 * u)[0])
    assert base.action_gain() is None  # the base itself is left as it was
