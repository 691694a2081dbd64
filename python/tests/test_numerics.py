"""Structural identities of the UNet blocks (determinism, layouts, masks)."""

import torch

from ardup_ref.nn import qkv_attention
from ardup_ref.unet import AttentionBlock, UNet, UNetConfig
from make_fixtures import randomize_

SMALL = dict(model_channels=16, channel_mult=[1, 2], attention_ds=[2], num_head_channels=8, norm_groups=8)


def test_determinism():
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        m = UNet(UNetConfig(temporal_attention=True, **SMALL))
        randomize_(m, 1)
        g = torch.Generator().manual_seed(2)
        outs.append(m(torch.randn(1, 6, 12, 8, 8, generator=g), torch.tensor([4])))
    assert torch.equal(outs[0], outs[1])


def test_legacy_and_new_order_agree_after_weight_permutation():
    c_leg = UNetConfig(attention_order="legacy", **SMALL)
    c_new = UNetConfig(attention_order="new", **SMALL)
    a, b = AttentionBlock(32, c_leg), AttentionBlock(32, c_new)
    randomize_(a, 3)
    b.load_state_dict(a.state_dict())
    H, ch = 32 // 8, 8
    # legacy rows are [head][q|k|v][ch]; new rows are [q|k|v][head][ch].
    idx = torch.arange(3 * 32).reshape(H, 3, ch).permute(1, 0, 2).reshape(-1)
    with torch.no_grad():
        b.qkv.weight.copy_(a.qkv.weight[idx])
        b.qkv.bias.copy_(a.qkv.bias[idx])
    x = torch.randn(2, 32, 3, 4, 4)
    assert torch.allclose(a(x), b(x), atol=1e-5)


def test_attention_frames_independent():
    blk = AttentionBlock(32, UNetConfig(**SMALL))
    randomize_(blk, 4)
    x = torch.randn(1, 32, 3, 4, 4)
    y = blk(x)
    x2 = x.clone()
    x2[:, :, 2] += 1.0
    assert torch.allclose(blk(x2)[:, :, :2], y[:, :, :2], atol=1e-6)


def test_resblock_norm_spans_frames():
    # Changing one frame must change the others' ResBlock outputs (GN over all frames).
    m = UNet(UNetConfig(temporal_conv=False, attention_ds=[], **{k: v for k, v in SMALL.items() if k != "attention_ds"}))
    randomize_(m, 5)
    rb = m.input_blocks[1][0]
    emb = torch.randn(1, 64)
    x = torch.randn(1, 16, 3, 4, 4)
    x2 = x.clone()
    x2[:, :, 2] *= 5
    assert not torch.allclose(rb(x, emb)[:, :, 0], rb(x2, emb)[:, :, 0], atol=1e-4)


def test_text_mask_hides_padded_tokens():
    qkv = torch.randn(2, 3 * 16, 5)
    ekv = torch.randn(2, 2 * 16, 4)
    mask = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 1]])
    y = qkv_attention(qkv, 2, "legacy", ekv, mask)
    ekv2 = ekv.clone()
    ekv2[0, :, 2:] = 100.0
    y2 = qkv_attention(qkv, 2, "legacy", ekv2, mask)
    assert torch.allclose(y[0], y2[0], atol=1e-6)
    assert torch.allclose(qkv_attention(qkv, 2, "legacy", ekv[:, :, :2]), qkv_attention(qkv, 2, "legacy", ekv, torch.tensor([[1, 1, 0, 0]] * 2)), atol=1e-6)
