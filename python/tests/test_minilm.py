import torch

from conftest import needs_minilm


@needs_minilm
def test_minilm_similarity_and_padding_invariance():
    from ardup_ref.text import load_minilm, tokenize

    m, tok = load_minilm()
    texts = ["put the red block in the green bowl", "put the red block into the green bowl", "put the blue cube in the red plate"]
    ids, mask = tokenize(tok, texts)
    with torch.no_grad():
        e = m(ids, mask)["embedding"]
        alone = m(*tokenize(tok, texts[:1]))["embedding"]
    assert (e[0] @ e[1]).item() > 0.99 and (e[0] @ e[2]).item() < 0.7
    assert torch.allclose(alone[0], e[0], atol=1e-5)  # padding to the batch longest changes nothing


@needs_minilm
def test_convert_minilm_f16(tmp_path):
    import convert_minilm
    from safetensors import safe_open

    from ardup_ref.text import BertConfig, BertEncoder, load_minilm, tokenize

    p = convert_minilm.convert(tmp_path / "text_encoder.safetensors", "f16")
    assert (tmp_path / "text_encoder.tokenizer.json").exists()
    ref, tok = load_minilm()
    with safe_open(str(p), framework="pt") as f:
        meta = f.metadata()
        sd = {k: f.get_tensor(k) for k in f.keys()}
    assert all(v.dtype == torch.float16 for v in sd.values())
    assert not any(k.startswith("pooler.") for k in sd)
    import json

    m = BertEncoder(BertConfig.from_dict(json.loads(meta["config"])))
    m.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    ids, mask = tokenize(tok, ["stack the blue cube on the yellow cube"])
    with torch.no_grad():
        cos = (m(ids, mask)["embedding"] * ref(ids, mask)["embedding"]).sum().item()
    assert cos > 0.9999
