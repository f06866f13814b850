"""ACT in Flax: the loss terms by hand, the seed's parameter count, the ResNet loader, learning."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxlab.bc import act


def test_masked_l1_ignores_padding():
    """Two steps real, one padded with a huge error: L1 = (|1| + |2| + |3| + |-2|) / (2 * 2) = 2."""
    pred = jnp.array([[[1.0, 2.0], [3.0, 0.0], [100.0, -100.0]]])
    target = jnp.array([[[0.0, 0.0], [0.0, 2.0], [0.0, 0.0]]])
    pad = jnp.array([[False, False, True]])
    assert float(act.masked_l1(pred, target, pad)) == pytest.approx(2.0)


def test_kl_matches_the_closed_form():
    """KL(N(mu, s^2) || N(0, 1)) = (s^2 + mu^2 - 1 - ln s^2) / 2 per dim, averaged over dims:
    mu = (1, 0), s^2 = (1, 4) -> (0.5 + (3 - ln 4) / 2) / 2."""
    mu = jnp.array([[1.0, 0.0]])
    logvar = jnp.log(jnp.array([[1.0, 4.0]]))
    want = (0.5 + (3 - math.log(4)) / 2) / 2
    assert float(act.kl_standard_normal(mu, logvar)) == pytest.approx(want, rel=1e-6)
    assert float(act.kl_standard_normal(jnp.zeros((3, 5)), jnp.zeros((3, 5)))) == 0.0


def test_seed_sizes_give_18_7M_parameters_and_300_tokens():
    cfg = act.ACTConfig()
    shapes = jax.eval_shape(lambda: act.init_variables(act.ACT(cfg), jax.random.PRNGKey(0)))
    n = act.param_count(shapes["params"])
    print(f"ACT at seed sizes: {n / 1e6:.2f}M parameters")
    assert abs(n / 1e6 - 18.7) < 0.1
    assert act.token_grid(cfg) == (15, 20)
    assert act.param_count(shapes["params"]["backbone"]) == 11_176_512  # torchvision resnet18 minus fc


def _fake_torchvision_state_dict(variables, rng):
    """A made-up resnet18 state dict with torchvision's names, shapes and layouts (OIHW)."""
    sd = {}

    def walk(tree, path):
        for k, v in tree.items():
            if isinstance(v, dict):
                walk(v, path + [k])
                continue
            mods = []
            for p in path:
                if p.startswith("layer"):
                    mods += p.split("_")
                elif p.startswith("downsample_"):
                    mods += ["downsample", p.split("_")[1]]
                else:
                    mods.append(p)
            name = ".".join(mods)
            shape = tuple(v.shape)
            if k == "kernel":
                sd[name + ".weight"] = rng.normal(size=(shape[3], shape[2], shape[0], shape[1])).astype(np.float32)
            elif k == "scale":
                sd[name + ".weight"] = rng.normal(size=shape).astype(np.float32)
            elif k == "bias":
                sd[name + ".bias"] = rng.normal(size=shape).astype(np.float32)

    walk(variables["params"]["backbone"], [])
    for k in [k for k in sd if k.endswith(".bias") and "bn" in k or "downsample.1.bias" in k]:
        base = k[: -len(".bias")]
        sd[base + ".running_mean"] = rng.normal(size=sd[k].shape).astype(np.float32)
        sd[base + ".running_var"] = rng.uniform(0.5, 2, size=sd[k].shape).astype(np.float32)
        sd[base + ".num_batches_tracked"] = np.array(7)
    sd["fc.weight"] = np.zeros((1000, 512), np.float32)
    sd["fc.bias"] = np.zeros((1000,), np.float32)
    return sd


def test_resnet_loader_maps_a_torchvision_state_dict_exactly(tmp_path):
    cfg = act.ACTConfig(d_model=32, n_heads=4, cvae_layers=1, fuser_layers=1, chunk_size=4, latent_dim=4,
                        image_height=32, image_width=32)
    shapes = jax.eval_shape(lambda: act.init_variables(act.ACT(cfg), jax.random.PRNGKey(0)))
    variables = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), shapes)
    sd = _fake_torchvision_state_dict(variables, np.random.default_rng(0))
    assert len([k for k in sd if not k.startswith("fc.") and not k.endswith("num_batches_tracked")]) == 100  # 20 convs + 20 BNs x 4
    np.savez(tmp_path / "resnet18.npz", **sd)
    out = act.load_torchvision_resnet18(tmp_path / "resnet18.npz", variables)
    p, s = out["params"]["backbone"], out["batch_stats"]["backbone"]
    np.testing.assert_array_equal(p["conv1"]["kernel"], sd["conv1.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(p["layer3_0"]["downsample_0"]["kernel"], sd["layer3.0.downsample.0.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(p["layer4_1"]["bn2"]["scale"], sd["layer4.1.bn2.weight"])
    np.testing.assert_array_equal(s["layer2_0"]["downsample_1"]["var"], sd["layer2.0.downsample.1.running_var"])
    np.testing.assert_array_equal(s["bn1"]["mean"], sd["bn1.running_mean"])
    # every backbone array was replaced (nothing left at its zero placeholder)
    assert all(np.abs(x).sum() > 0 for x in jax.tree.leaves(p) + jax.tree.leaves(s))
    # the stem computes what torch's conv1 + frozen bn1 would (NCHW / OIHW reference)
    x = np.random.default_rng(1).normal(size=(1, 3, 16, 16)).astype(np.float32)
    ref = jax.lax.conv_general_dilated(x, sd["conv1.weight"], (2, 2), ((3, 3), (3, 3)), dimension_numbers=("NCHW", "OIHW", "NCHW"))
    ref = (ref - sd["bn1.running_mean"][:, None, None]) / np.sqrt(sd["bn1.running_var"][:, None, None] + 1e-5)
    ref = ref * sd["bn1.weight"][:, None, None] + sd["bn1.bias"][:, None, None]
    conv = act._conv(64, 7, 2, 3, "conv1").apply({"params": p["conv1"]}, x.transpose(0, 2, 3, 1))
    bn = act.FrozenBatchNorm().apply({"params": p["bn1"], "batch_stats": s["bn1"]}, conv)
    np.testing.assert_allclose(bn.transpose(0, 3, 1, 2), ref, rtol=1e-4, atol=1e-4)
    # a wrong name is an error, not a silent skip
    np.savez(tmp_path / "bad.npz", **{"layer9.0.conv1.weight": np.zeros((8, 8, 3, 3), np.float32)})
    with pytest.raises(ValueError, match="layer9"):
        act.load_torchvision_resnet18(tmp_path / "bad.npz", variables)


def test_act_trains_and_its_loss_falls(demos, tiny_act_cfg):
    """A few jitted steps of the real training loop on scripted demos: the loss falls, the
    chunk comes out in degrees, and the decoder's cross-attention is retrievable per query."""
    from mjxlab.tasks.arm import job

    cfg = job.Config(model=tiny_act_cfg, train=job.TrainConfig(lr=1e-3, backbone_lr=1e-3, batch_size=8))
    model = act.ACT(tiny_act_cfg)
    tx = job.make_optimizer(cfg.train)
    learner = job.init_learner(cfg, model, tx)
    print(f"tiny ACT: {act.param_count(learner.params)} parameters")
    data_np = {k: demos[k][:2] for k in ("image", "state", "action", "length")}
    norm = act.Normalizer.fit(data_np["state"], data_np["action"])
    data = {k: jnp.asarray(v) for k, v in data_np.items()}
    step = job.make_train_chunk(model, tx, 8, 15)
    losses = []
    for _ in range(3):
        learner, m = step(learner, data, norm)
        losses.append(float(m["loss"]))
    assert losses[-1] < 0.7 * losses[0], losses
    assert int(learner.step) == 45

    variables = {"params": learner.params, "batch_stats": learner.batch_stats}
    img = jnp.asarray(demos["image"][0, :2], jnp.float32) / 255.0
    predict = jax.jit(lambda v, n, i, st: act.predict_chunk(model, v, n, i, st, with_attention=True))
    chunk, attn = predict(variables, norm, img, jnp.asarray(demos["state"][0, :2]))
    assert chunk.shape == (2, 10, 5) and np.all(np.isfinite(np.asarray(chunk)))
    assert 0.0 < float(chunk[..., :4].mean()) < 180.0  # degrees, not normalised units
    h, w = act.token_grid(tiny_act_cfg)
    assert attn[0].shape == (2, 4, 10, h * w + 2)  # [B, heads, queries, visual + state + z]
    np.testing.assert_allclose(np.asarray(attn[0]).sum(-1), 1.0, atol=1e-5)


def test_stem_pool_is_the_padded_max_pool_exactly():
    """The ONNX-friendly stem pool (explicit -inf pad, VALID) equals `nn.max_pool` with padding 1,
    bit for bit, on odd and even sizes and negative inputs (where a zero pad would differ)."""
    import flax.linen as nn

    for shape in [(2, 24, 32, 3), (1, 25, 33, 2)]:
        x = jax.random.normal(jax.random.PRNGKey(0), shape) - 3.0
        want = nn.max_pool(x, (3, 3), (2, 2), padding=((1, 1), (1, 1)))
        assert bool(jnp.array_equal(act.max_pool_3x3_stride2(x), want))
