import torch

from ardup_ref.idm import IDMConfig, LatentIDM
from ardup_ref.nn import PseudoConv3d, timestep_embedding
from ardup_ref.text import BertConfig, BertEncoder, T5Config, T5Encoder
from ardup_ref.unet import UNet, UNetConfig, build_input
from ardup_ref.vae import AutoencoderKL, TAESDConfig, TAESDDecoder, VAEConfig

SMALL = dict(model_channels=16, channel_mult=[1, 2], num_res_blocks=1, attention_ds=[2], num_head_channels=8, norm_groups=8)


def test_unet_psi_f1_shape():
    m = UNet(UNetConfig(in_channels=8, frames=1, temporal_conv=False, text_emb_dim=12, **SMALL))
    x = build_input(torch.randn(2, 1, 4, 8, 8), torch.randn(2, 4, 8, 8))
    assert x.shape == (2, 1, 8, 8, 8)
    assert m(x, torch.tensor([0, 99]), torch.randn(2, 12)).shape == (2, 1, 4, 8, 8)


def test_unet_phi_f6_shape_all_options():
    cfg = UNetConfig(in_channels=12, frames=6, temporal_attention=True, scale_shift_norm=True,
                     text_emb_dim=12, text_ctx_dim=10, **SMALL)
    m = UNet(cfg)
    x = build_input(torch.randn(1, 6, 4, 8, 8), torch.randn(1, 4, 8, 8), torch.randn(1, 4, 8, 8))
    assert x.shape == (1, 6, 12, 8, 8)
    y = m(x, torch.tensor([5]), torch.randn(1, 12), torch.randn(1, 3, 10), torch.ones(1, 3))
    assert y.shape == (1, 6, 4, 8, 8)


def test_unet_three_levels_odd_attention():
    m = UNet(UNetConfig(in_channels=12, channel_mult=[1, 2, 2], attention_ds=[2, 4], model_channels=32, num_head_channels=32))
    assert m(torch.randn(1, 6, 12, 16, 16), torch.tensor([3])).shape == (1, 6, 4, 16, 16)


def test_build_input_order():
    xt, o, x0 = torch.randn(1, 6, 4, 2, 2), torch.randn(1, 4, 2, 2), torch.randn(1, 4, 2, 2)
    x = build_input(xt, o, x0)
    assert torch.equal(x[:, :, :4], xt)
    assert torch.equal(x[:, 3, 4:8], o) and torch.equal(x[:, 5, 8:], x0)


def test_timestep_embedding_cos_first():
    e = timestep_embedding(torch.tensor([0, 3]), 8)
    assert torch.allclose(e[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    assert torch.isclose(e[1, 0], torch.cos(torch.tensor(3.0)))
    assert torch.isclose(e[1, 4], torch.sin(torch.tensor(3.0)))


def test_pseudo_conv_identity_init_is_per_frame_conv():
    c = PseudoConv3d(3, 5, 3)
    x = torch.randn(2, 3, 4, 6, 6)
    y = c(x)
    ref = torch.stack([c.spatial_conv(x[:, :, f]) for f in range(4)], dim=2)
    assert torch.allclose(y, ref, atol=1e-6)


def test_pseudo_conv_temporal_taps():
    c = PseudoConv3d(2, 2, 3)
    with torch.no_grad():
        c.temporal_conv.weight.normal_()
        c.temporal_conv.bias.normal_()
    x = torch.randn(1, 2, 3, 4, 4)
    y = c(x)
    s = torch.stack([c.spatial_conv(x[:, :, f]) for f in range(3)], dim=2)  # [1, C, F, H, W]
    w, b = c.temporal_conv.weight, c.temporal_conv.bias
    # frame 0: taps 1 (centre) on s0 and 2 on s1; zero padding before frame 0.
    ref0 = torch.einsum("oi,bihw->bohw", w[:, :, 1], s[:, :, 0]) + torch.einsum("oi,bihw->bohw", w[:, :, 2], s[:, :, 1]) + b[None, :, None, None]
    assert torch.allclose(y[:, :, 0], ref0, atol=1e-5)


def test_vae_f4_and_f8():
    for boc, f in (([16, 16, 32], 4), ([16, 16, 32, 32], 8)):
        v = AutoencoderKL(VAEConfig(block_out_channels=boc, norm_num_groups=8))
        assert v.cfg.downsample_factor == f
        z = v.encode(torch.randn(1, 3, 32, 32))
        assert z.shape == (1, 4, 32 // f, 32 // f)
        assert v.decode(z).shape == (1, 3, 32, 32)


def test_taesd_shape():
    m = TAESDDecoder(TAESDConfig(channels=16, num_upsamples=3, blocks_per_stage=1))
    assert m(torch.randn(1, 4, 4, 4)).shape == (1, 3, 32, 32)


def test_idm_shape_and_normalisation():
    cfg = IDMConfig(latent_size=[8, 8], channels=[16, 32], norm_groups=8, action_mean=[1.0] * 7, action_std=[2.0] * 7)
    m = LatentIDM(cfg)
    y = m(torch.randn(3, 2, 4, 8, 8))
    assert y.shape == (3, 7)
    assert torch.allclose(m.normalize(m.denormalize(y)), y, atol=1e-6)
    assert m.plan_actions(torch.randn(2, 7, 4, 8, 8)).shape == (2, 6, 7)


def test_text_encoders_shapes_and_mask():
    b = BertEncoder(BertConfig(vocab_size=50, hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64))
    ids = torch.randint(0, 50, (2, 6))
    mask = torch.tensor([[1] * 6, [1] * 4 + [0] * 2])
    o = b(ids, mask)
    assert o["hidden"].shape == (2, 6, 32) and o["embedding"].shape == (2, 32)
    # Padded tokens must not change the real tokens or the pooled vector.
    ids2 = ids.clone()
    ids2[1, 4:] = 7
    o2 = b(ids2, mask)
    assert torch.allclose(o["pooled"][1], o2["pooled"][1], atol=1e-6)
    t5 = T5Encoder(T5Config(vocab_size=50, d_model=32, d_kv=8, d_ff=40, num_layers=2, num_heads=4))
    assert t5(ids, mask).shape == (2, 6, 32)
    t5r = T5Encoder(T5Config(vocab_size=50, d_model=32, d_kv=8, d_ff=40, num_layers=1, num_heads=4, feed_forward_proj="relu"))
    assert "encoder.block.0.layer.1.DenseReluDense.wi.weight" in t5r.state_dict()
