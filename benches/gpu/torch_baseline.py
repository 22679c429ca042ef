#!/usr/bin/env python3
"""PyTorch baseline of the OpenVLA-OFT-7B serve, same shapes as cleangate's `synthetic:oft-7b` dense serve.

What it times (one policy query, batch 1, bf16, 2 views, N prompt tokens, L = 571 + N):
  vision    DINOv2 ViT-L/14-reg4 (23 blocks) + SigLIP SO400M/14 (26 blocks) on 2 views: the blocks the tap needs
  projector 3-layer fused GELU MLP on 512 patch tokens (+ the proprio projector)
  llm       Llama-2-7B decoder, 32 layers, full bidirectional SDPA attention, final RMSNorm (no lm_head)
  head      MLPResNet L1 action head on the 56 head rows
Each stage eager, and the whole query as one CUDA-graph replay. Weights are random (timm / transformers
modules built with their own constructors, no download). Clock: CUDA events around the region, after
warm-up; p50/p95/p99 over --iters runs.

Run on a GPU machine: python3 benches/gpu/torch_baseline.py --iters 50 --json $OUT/torch_baseline.json
"""
import argparse
import json
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def pct(xs, q):
    xs = sorted(xs)
    i = min(len(xs) - 1, max(0, int(round(q / 100.0 * (len(xs) - 1)))))
    return xs[i]


def summary(xs):
    return {"p50": pct(xs, 50), "p95": pct(xs, 95), "p99": pct(xs, 99), "max": max(xs), "count": len(xs)}


class MLPResNetHead(nn.Module):
    def __init__(self, hidden=4096, action_dim=7):
        super().__init__()
        d_in = hidden * action_dim
        self.layer_norm1 = nn.LayerNorm(d_in)
        self.fc1 = nn.Linear(d_in, hidden)
        self.blocks = nn.ModuleList([nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden)) for _ in range(2)])
        self.layer_norm2 = nn.LayerNorm(hidden)
        self.fc2 = nn.Linear(hidden, action_dim)

    def forward(self, x):
        x = F.relu(self.fc1(self.layer_norm1(x)))
        for b in self.blocks:
            x = x + F.relu(b(x))
        return self.fc2(self.layer_norm2(x))


def build(args, dev, dt):
    import timm
    from transformers import LlamaConfig
    from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRMSNorm, LlamaRotaryEmbedding

    dino = timm.create_model("vit_large_patch14_reg4_dinov2", pretrained=False, num_classes=0, img_size=224)
    sig = timm.create_model("vit_so400m_patch14_siglip_224", pretrained=False, num_classes=0, img_size=224)
    dino.blocks = dino.blocks[: len(dino.blocks) - 1]  # tap after block depth-2: the last block is not needed
    sig.blocks = sig.blocks[: len(sig.blocks) - 1]
    vis_dim = dino.embed_dim + sig.embed_dim
    proj = nn.Sequential(nn.Linear(vis_dim, 4 * vis_dim), nn.GELU(), nn.Linear(4 * vis_dim, 4096), nn.GELU(), nn.Linear(4096, 4096))
    proprio = nn.Sequential(nn.Linear(8, 4096), nn.GELU(), nn.Linear(4096, 4096))
    cfg = LlamaConfig(hidden_size=4096, intermediate_size=11008, num_attention_heads=32, num_key_value_heads=32,
                      num_hidden_layers=32, rms_norm_eps=1e-6, vocab_size=32064)
    cfg._attn_implementation = "sdpa"
    layers = nn.ModuleList([LlamaDecoderLayer(cfg, i) for i in range(cfg.num_hidden_layers)])
    for l in layers:
        l.self_attn.is_causal = False  # OFT: full bidirectional attention
    norm = LlamaRMSNorm(4096, eps=1e-6)
    rope = LlamaRotaryEmbedding(config=cfg)
    head = MLPResNetHead()
    mods = dict(dino=dino, sig=sig, proj=proj, proprio=proprio, layers=layers, norm=norm, head=head)
    for m in mods.values():
        m.to(device=dev, dtype=dt).eval()
    rope.to(dev)
    mods["rope"] = rope
    return mods


def vit_patches(vit, x, n_prefix):
    x = vit.patch_embed(x)
    x = vit._pos_embed(x)
    x = vit.norm_pre(x)
    for b in vit.blocks:
        x = b(x)
    return x[:, n_prefix:]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--prompt-tokens", type=int, default=34)
    ap.add_argument("--json", default=None)
    ap.add_argument("--gap-ms", type=float, default=0.0,
                    help="idle milliseconds before each timed iteration (0: back to back), as oft_serve_gpu --gap-ms")
    args = ap.parse_args()
    torch.backends.cuda.matmul.allow_tf32 = False
    dev, dt = torch.device("cuda"), torch.bfloat16
    torch.manual_seed(0)
    t0 = time.time()
    # Build straight on the GPU in bf16 (a CPU fp32 init of 7.7 B parameters would take minutes).
    torch.set_default_dtype(dt)
    with torch.device(dev):
        m = build(args, dev, dt)
    torch.set_default_dtype(torch.float32)
    print(f"built modules in {time.time() - t0:.1f}s on {torch.cuda.get_device_name()}", flush=True)
    n = args.prompt_tokens
    L = 571 + n
    pix = torch.randn(2, 6, 224, 224, device=dev, dtype=dt)
    prop = torch.randn(1, 8, device=dev, dtype=dt)
    text = torch.randn(1, n, 4096, device=dev, dtype=dt) * 0.02
    bos = torch.randn(1, 1, 4096, device=dev, dtype=dt) * 0.02
    stop = torch.randn(1, 1, 4096, device=dev, dtype=dt) * 0.02
    pos = torch.arange(L, device=dev).unsqueeze(0)

    def vision():
        d = vit_patches(m["dino"], pix[:, :3], 5)
        s = vit_patches(m["sig"], pix[:, 3:], 0)
        return torch.cat([d, s], dim=2).reshape(1, 512, -1)

    def projector(feat):
        return m["proj"](feat), m["proprio"](prop).unsqueeze(1)

    def llm(patches, ptok):
        h = torch.cat([bos, patches, ptok, text, torch.zeros(1, 56, 4096, device=dev, dtype=dt), stop], dim=1)
        pe = m["rope"](h, pos)
        for layer in m["layers"]:
            out = layer(h, attention_mask=None, position_ids=pos, position_embeddings=pe)
            h = out[0] if isinstance(out, tuple) else out
        return m["norm"](h)

    def head(h):
        rows = h[:, 513 + n: 513 + n + 56].reshape(1, 8, 7 * 4096)
        return m["head"](rows)

    def full():
        f = vision()
        p, pt = projector(f)
        return head(llm(p, pt))

    stages = {}
    with torch.inference_mode():
        # sanity: bidirectional (changing the last token changes the first hidden row)
        f = vision(); p, pt = projector(f)
        a = llm(p, pt)[0, 0].float()
        stop.add_(1.0)
        b = llm(p, pt)[0, 0].float()
        stop.sub_(1.0)
        assert (a - b).abs().max().item() > 0, "attention is causal, expected bidirectional"
        ev = lambda: torch.cuda.Event(enable_timing=True)

        def time_fn(fn, iters):
            for _ in range(args.warmup):
                fn()
            torch.cuda.synchronize()
            ts = []
            for _ in range(iters):
                if args.gap_ms > 0:
                    time.sleep(args.gap_ms / 1e3)
                s, e = ev(), ev()
                s.record(); fn(); e.record()
                e.synchronize()
                ts.append(s.elapsed_time(e))
            return ts

        feat = vision(); pp, ptt = projector(feat); hh = llm(pp, ptt)
        stages["vision"] = summary(time_fn(vision, args.iters))
        stages["projector"] = summary(time_fn(lambda: projector(feat), args.iters))
        stages["llm"] = summary(time_fn(lambda: llm(pp, ptt), args.iters))
        stages["head"] = summary(time_fn(lambda: head(hh), args.iters))
        eager = summary(time_fn(full, args.iters))
        # CUDA graph of the whole query
        s = torch.cuda.Stream()
        s.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(s):
            for _ in range(3):
                full()
        torch.cuda.current_stream().wait_stream(s)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            static_out = full()
        graph = summary(time_fn(g.replay, args.iters))
    res = {"device": torch.cuda.get_device_name(), "torch": torch.__version__, "prompt_tokens": n, "tokens": L,
           "eager_ms": eager, "graph_ms": graph, "eager_stages_ms": stages}
    print(f"{'pytorch':<22}{'p50 ms':>9}{'p95':>9}{'p99':>9}")
    for k, v in [("eager (all stages)", eager), ("cuda-graph replay", graph)] + [(f"  eager {k}", v) for k, v in stages.items()]:
        print(f"{k:<22}{v['p50']:>9.2f}{v['p95']:>9.2f}{v['p99']:>9.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
