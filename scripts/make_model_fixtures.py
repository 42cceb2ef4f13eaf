#!/usr/bin/env python3
"""Make the tiny reference checkpoints that crates/laco-model's tests compare against.

Each fixture is a Hugging Face style folder (config.json + model.safetensors) holding a
tiny randomly initialised decoder, plus expected_logits.json: the logits that the
reference implementation (Hugging Face transformers, eager attention, float32, CPU)
computes for a fixed token sequence, and the tokens that its greedy `generate` emits
from a prefix of that sequence. The Rust tests load the folders with `laco_model::Model`
and compare; CI has no Python, so the generated files are committed.

Fixtures (under crates/laco-model/tests/fixtures/):
  llama-tiny         llama, hidden 32, 2 layers, 4 heads, 2 KV heads, vocab 64, untied
                     LM head, config in the newer `rope_parameters` form.
  qwen2-tiny         qwen2 (q/k/v bias), 4 heads, 1 KV head, tied LM head, rope_theta 1e6,
                     config rewritten into the older top-level `rope_theta` form.
  llama3-rope-tiny   llama with attention_bias and mlp_bias, head_dim 16 (not hidden/heads),
                     `llama3` rotary scaling whose wavelengths fall in all three bands.

Weights are redrawn after construction so that nothing is at its default value (norm
gains around 1, nonzero biases, weight scale ~1/sqrt(fan_in)): a loader that skipped a
tensor, or a forward that ignored a bias or a norm gain, would not match.

How they were made (any machine with PyPI access; torch from PyPI, CPU is enough):

    python3 -m venv /tmp/ref-venv
    /tmp/ref-venv/bin/pip install torch transformers safetensors numpy
    /tmp/ref-venv/bin/python scripts/make_model_fixtures.py

Versions used for the committed fixtures: Python 3.11.7, torch 2.15.0, transformers 5.27.1,
safetensors 0.8.0, numpy 2.4.6. The script is deterministic for a given torch version.
"""

import json
import math
import pathlib
import sys

import torch
import transformers
from transformers import LlamaConfig, LlamaForCausalLM, Qwen2Config, Qwen2ForCausalLM

ROOT = pathlib.Path(__file__).resolve().parent.parent
OUT = ROOT / "crates" / "laco-model" / "tests" / "fixtures"

TOKENS = [1, 5, 9, 17, 33, 2, 63, 40, 11, 7, 0, 25]
GEN_PREFIX = 5
GEN_NEW = 8


def redraw(model: torch.nn.Module, seed: int) -> None:
    """Replace every parameter with seeded values away from the constructor defaults."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            if name.endswith("norm.weight") or "layernorm" in name:
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
            elif name.endswith(".bias"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            elif name.endswith("embed_tokens.weight"):
                p.copy_(torch.randn(p.shape, generator=gen))
            else:
                fan_in = p.shape[1]
                p.copy_(torch.randn(p.shape, generator=gen) / math.sqrt(fan_in))


def legacy_rope_form(config_path: pathlib.Path) -> None:
    """Rewrite `rope_parameters` into the older top-level `rope_theta` + `rope_scaling` form."""
    cfg = json.loads(config_path.read_text())
    params = cfg.pop("rope_parameters")
    assert params.get("rope_type", "default") == "default", params
    cfg["rope_theta"] = params["rope_theta"]
    cfg["rope_scaling"] = None
    config_path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")


def make(name: str, cls, config, seed: int, legacy_rope: bool = False) -> None:
    out = OUT / name
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = cls(config).to(torch.float32).eval()
    redraw(model, seed)
    model.save_pretrained(out, safe_serialization=True)
    for extra in ("generation_config.json",):
        (out / extra).unlink(missing_ok=True)
    (out / "model.safetensors").chmod(0o644)  # save_pretrained writes 0600
    if legacy_rope:
        legacy_rope_form(out / "config.json")

    # Reload from disk so the expectations are computed from exactly the files committed.
    ref = cls.from_pretrained(out, attn_implementation="eager", dtype=torch.float32).eval()
    ids = torch.tensor([TOKENS])
    with torch.no_grad():
        logits = ref(input_ids=ids).logits[0]
        gen = ref.generate(
            ids[:, :GEN_PREFIX],
            max_new_tokens=GEN_NEW,
            do_sample=False,
            eos_token_id=None,
            pad_token_id=0,
        )[0, GEN_PREFIX:]
    expected = {
        "tokens": TOKENS,
        "logits": [[float(x) for x in row] for row in logits.tolist()],
        "greedy": {
            "prompt": TOKENS[:GEN_PREFIX],
            "max_new": GEN_NEW,
            "generated": [int(t) for t in gen.tolist()],
        },
        "reference": (
            f"transformers {transformers.__version__}, torch {torch.__version__}, "
            "eager attention, float32, CPU"
        ),
    }
    (out / "expected_logits.json").write_text(json.dumps(expected) + "\n")
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"{name}: {size / 1024:.1f} KiB, logits |max| {logits.abs().max().item():.3f}")


def main() -> int:
    common = dict(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=2,
        num_attention_heads=4,
        rms_norm_eps=1e-6,
        max_position_embeddings=128,
    )
    make(
        "llama-tiny",
        LlamaForCausalLM,
        LlamaConfig(**common, num_key_value_heads=2, tie_word_embeddings=False),
        seed=1,
    )
    make(
        "qwen2-tiny",
        Qwen2ForCausalLM,
        Qwen2Config(
            **common,
            num_key_value_heads=1,
            tie_word_embeddings=True,
            rope_theta=1_000_000.0,
            use_sliding_window=False,
        ),
        seed=2,
        legacy_rope=True,
    )
    make(
        "llama3-rope-tiny",
        LlamaForCausalLM,
        LlamaConfig(
            **common,
            num_key_value_heads=2,
            head_dim=16,
            attention_bias=True,
            mlp_bias=True,
            tie_word_embeddings=False,
            rope_parameters={
                "rope_type": "llama3",
                "rope_theta": 500_000.0,
                "factor": 8.0,
                "low_freq_factor": 1.0,
                "high_freq_factor": 4.0,
                "original_max_position_embeddings": 16,
            },
        ),
        seed=3,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
