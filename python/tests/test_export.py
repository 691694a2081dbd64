import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from ardup_ref.export import load_component, read_metadata, save_component
from ardup_ref.idm import IDMConfig, LatentIDM
from ardup_ref.text import T5Config, T5Encoder
from ardup_ref.unet import UNet, UNetConfig
from ardup_ref.vae import AutoencoderKL, TAESDConfig, TAESDDecoder, VAEConfig

SMALL = dict(model_channels=16, channel_mult=[1, 2], attention_ds=[2], num_head_channels=8, norm_groups=8)


def models():
    return [
        ("vae", AutoencoderKL(VAEConfig(block_out_channels=[16, 32], norm_num_groups=8))),
        ("taesd", TAESDDecoder(TAESDConfig(channels=8))),
        ("planner", UNet(UNetConfig(temporal_attention=True, text_ctx_dim=8, text_emb_dim=8, **SMALL))),
        ("active_region", UNet(UNetConfig(in_channels=8, frames=1, temporal_conv=False, **SMALL))),
        ("idm", LatentIDM(IDMConfig(latent_size=[8, 8], channels=[16, 16], norm_groups=8))),
        ("text_encoder", T5Encoder(T5Config(vocab_size=20, d_model=16, d_kv=4, d_ff=24, num_layers=2, num_heads=4))),
    ]


@pytest.mark.parametrize("dtype", ["f32", "f16"])
def test_round_trip_keys_and_values(tmp_path, dtype):
    for comp, m in models():
        p = tmp_path / f"{comp}.safetensors"
        save_component(p, m, comp, dtype)
        meta = read_metadata(p)
        assert meta["ardup_format"] == "1" and meta["component"] == comp and meta["dtype"] == dtype
        assert json.loads(meta["config"]) == m.cfg.to_dict()
        file_keys = set(load_file(str(p)))
        assert file_keys == set(m.state_dict()), comp
        m2, _ = load_component(p)
        for k, v in m.state_dict().items():
            tol = 0 if dtype == "f32" else 1e-3 * max(1.0, v.abs().max().item())
            assert torch.allclose(m2.state_dict()[k].float(), v.float(), atol=tol), (comp, k)


def test_key_conventions():
    keys = set(UNet(UNetConfig(temporal_attention=True, text_ctx_dim=8, text_emb_dim=8, **SMALL)).state_dict())
    for k in ["time_embed.0.weight", "time_embed.2.bias", "text_proj.weight",
              "input_blocks.0.0.spatial_conv.weight", "input_blocks.0.0.temporal_conv.weight",
              "input_blocks.2.0.op.temporal_conv.weight", "input_blocks.3.0.skip_connection.spatial_conv.weight",
              "input_blocks.3.1.qkv.weight", "input_blocks.3.1.encoder_kv.weight", "input_blocks.3.2.qkv.weight",
              "middle_block.1.proj_out.weight", "middle_block.2.qkv.weight", "middle_block.3.emb_layers.1.weight",
              "output_blocks.1.3.conv.spatial_conv.weight", "out.0.weight", "out.2.temporal_conv.bias"]:
        assert k in keys, k
    assert not any("skip_connection.temporal_conv" in k for k in keys)  # 1x1 convs have no temporal part
    plain = set(UNet(UNetConfig(in_channels=8, frames=1, temporal_conv=False, **SMALL)).state_dict())
    assert "input_blocks.0.0.weight" in plain and "out.2.weight" in plain
    assert "output_blocks.1.2.conv.weight" in plain  # Res, Attn, Upsample
    vae = set(AutoencoderKL(VAEConfig(block_out_channels=[16, 32], norm_num_groups=8)).state_dict())
    for k in ["encoder.conv_in.weight", "encoder.down_blocks.0.resnets.0.norm1.weight",
              "encoder.down_blocks.0.downsamplers.0.conv.weight", "encoder.down_blocks.1.resnets.0.conv_shortcut.weight",
              "encoder.mid_block.attentions.0.to_q.weight", "encoder.mid_block.attentions.0.to_out.0.weight",
              "encoder.mid_block.attentions.0.group_norm.weight", "encoder.conv_norm_out.weight",
              "decoder.up_blocks.0.resnets.1.conv2.weight", "decoder.up_blocks.0.upsamplers.0.conv.weight",
              "decoder.up_blocks.1.resnets.0.conv_shortcut.weight", "quant_conv.weight", "post_quant_conv.weight"]:
        assert k in vae, k
    assert "decoder.up_blocks.0.resnets.2.conv1.weight" not in vae  # layers_per_block + 1 = 2


def test_strict_load_rejects_renamed_key(tmp_path):
    m = LatentIDM(IDMConfig(latent_size=[8, 8], channels=[16, 16], norm_groups=8))
    p = tmp_path / "idm.safetensors"
    save_component(p, m, "idm")
    t = load_file(str(p))
    t["head.weight_renamed"] = t.pop("head.weight")
    save_file(t, str(p), metadata=read_metadata(p))
    with pytest.raises(RuntimeError):
        load_component(p)


def test_rejects_unknown_dtype(tmp_path):
    with pytest.raises(ValueError):
        save_component(tmp_path / "x.safetensors", TAESDDecoder(TAESDConfig(channels=8)), "taesd", "bf16")


def test_idm_action_stats_in_metadata(tmp_path):
    cfg = IDMConfig(latent_size=[8, 8], channels=[16], norm_groups=8, action_mean=[0.5] * 7, action_std=[3.0] * 7)
    p = tmp_path / "idm.safetensors"
    save_component(p, LatentIDM(cfg), "idm")
    c = json.loads(read_metadata(p)["config"])
    assert c["action_mean"] == [0.5] * 7 and c["action_std"] == [3.0] * 7 and len(c["action_names"]) == 7


def test_two_exports_of_the_same_weights_are_the_same_bytes(tmp_path):
    """Eval journals fingerprint a weight file's bytes, so an export must be a function of its content."""
    torch.manual_seed(0)
    m = LatentIDM(IDMConfig(latent_size=[8, 8], channels=[16, 16], norm_groups=8, keypoints=4, suction="logit", target="pose"))
    a, b = tmp_path / "a.safetensors", tmp_path / "b.safetensors"
    save_component(a, m, "idm", "f16")
    save_component(b, m, "idm", "f16")
    assert a.read_bytes() == b.read_bytes()
    assert (8 + int.from_bytes(a.read_bytes()[:8], "little")) % 8 == 0
    back, meta = load_component(a)
    assert meta["component"] == "idm" and not list(tmp_path.glob("*.tmp"))
    for k, v in m.state_dict().items():
        assert torch.allclose(back.state_dict()[k], v.half().float()), k
