#!/usr/bin/env python3
"""Independent reference for the Rust `bert` encoder on sentence-transformers all-MiniLM-L6-v2.

Usage: minilm_reference.py MODEL_DIR TEXT...

Reads MODEL_DIR/{config.json, model.safetensors, tokenizer.json}; tokenises with the Python
`tokenizers` package (the file's fixed padding is turned off; its truncation is kept); runs the
BERT encoder written out here in numpy (float64): embeddings + LayerNorm, N layers of multi-head
self-attention and exact-erf GELU feed-forward with post-LayerNorms, then mean pooling over the
tokens and L2 normalisation (the sentence-transformers recipe). Prints JSON
{"embeddings": [[...], ...], "ids": [[...], ...]}. Shares no code with the Rust side.
"""
import json
import math
import sys

import numpy as np
from safetensors.numpy import load_file
from tokenizers import Tokenizer


def layer_norm(x, w, b, eps):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * w + b


_erf = np.frompyfunc(math.erf, 1, 1)


def gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)).astype(np.float64))


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    d = sys.argv[1]
    texts = sys.argv[2:]
    cfg = json.load(open(f"{d}/config.json"))
    raw = load_file(f"{d}/model.safetensors")
    prefix = "bert." if "bert.embeddings.word_embeddings.weight" in raw else ""
    W = {k[len(prefix):]: v.astype(np.float64) for k, v in raw.items() if k.startswith(prefix)}
    tok = Tokenizer.from_file(f"{d}/tokenizer.json")
    tok.no_padding()
    eps = cfg["layer_norm_eps"]
    heads = cfg["num_attention_heads"]
    hidden = cfg["hidden_size"]
    hd = hidden // heads
    assert cfg["hidden_act"] == "gelu", cfg["hidden_act"]

    out, all_ids = [], []
    for t in texts:
        ids = tok.encode(t).ids
        all_ids.append(ids)
        n = len(ids)
        x = (W["embeddings.word_embeddings.weight"][ids]
             + W["embeddings.position_embeddings.weight"][:n]
             + W["embeddings.token_type_embeddings.weight"][0])
        x = layer_norm(x, W["embeddings.LayerNorm.weight"], W["embeddings.LayerNorm.bias"], eps)
        for i in range(cfg["num_hidden_layers"]):
            p = f"encoder.layer.{i}."

            def lin(name, v):
                return v @ W[p + name + ".weight"].T + W[p + name + ".bias"]

            q = lin("attention.self.query", x).reshape(n, heads, hd).transpose(1, 0, 2)
            k = lin("attention.self.key", x).reshape(n, heads, hd).transpose(1, 0, 2)
            v = lin("attention.self.value", x).reshape(n, heads, hd).transpose(1, 0, 2)
            s = q @ k.transpose(0, 2, 1) / math.sqrt(hd)
            s = np.exp(s - s.max(-1, keepdims=True))
            s = s / s.sum(-1, keepdims=True)
            ctx = (s @ v).transpose(1, 0, 2).reshape(n, hidden)
            x = layer_norm(lin("attention.output.dense", ctx) + x,
                           W[p + "attention.output.LayerNorm.weight"],
                           W[p + "attention.output.LayerNorm.bias"], eps)
            h = gelu(lin("intermediate.dense", x))
            x = layer_norm(lin("output.dense", h) + x,
                           W[p + "output.LayerNorm.weight"], W[p + "output.LayerNorm.bias"], eps)
        e = x.mean(0)
        e = e / np.linalg.norm(e)
        out.append([float(v) for v in e])
    json.dump({"embeddings": out, "ids": all_ids}, sys.stdout)
    print()


if __name__ == "__main__":
    main()
