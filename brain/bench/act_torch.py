"""PyTorch reference of the Rust ACT policy (brain/src/act/), for benchmarking only.

Never used by CI or the tests. Usage (venv from setup_torch.sh):
    python act_torch.py CONFIG.json [--infer-runs 10] [--train-steps 5] [--attn sdpa|naive] [--fused]
CONFIG.json is the serde JSON of the Rust `ActConfig`; `backbone` is "ResNet18" or
{"Narrow": {"channels": [...]}}. Prints one JSON line with the timings on random inputs.
The layer structure, widths, norms, token layout and loss follow the Rust model one to one;
only the initialisation differs (torch defaults), which does not change the cost.
"""
import argparse, json, math, statistics, sys, time

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

IMAGENET_MEAN, IMAGENET_STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
ATTN = "sdpa"  # or "naive": explicit matmul-softmax-matmul, as candle does


def group_norm(c):  # the largest group count <= 8 that divides c (as layers.rs)
    return nn.GroupNorm(next(g for g in range(min(8, c), 0, -1) if c % g == 0), c, eps=1e-5)


class BasicBlock(nn.Module):  # torchvision's BasicBlock with group norm (Narrow backbone)
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = group_norm(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), group_norm(cout))

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class Backbone(nn.Module):
    """(N, 3, H, W) in [0, 1] -> (N, F, h, w); ImageNet normalisation first."""

    def __init__(self, kind):
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        if kind == "ResNet18":  # up to layer4, batch norm frozen in eval semantics
            r = torchvision.models.resnet18(weights=None)
            self.body = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3, r.layer4)
            self.frozen_bn = True
            self.channels = 512
        else:
            ch = kind["Narrow"]["channels"]
            layers = [nn.Conv2d(3, ch[0], 3, 2, 1, bias=False), group_norm(ch[0]), nn.ReLU()]
            for cin, cout in zip([ch[0]] + ch[:-1], ch):
                layers.append(BasicBlock(cin, cout, 2))
            self.body = nn.Sequential(*layers)
            self.frozen_bn = False
            self.channels = ch[-1]

    def train(self, mode=True):
        super().train(mode)
        if self.frozen_bn:  # running statistics are constants; the affine parameters train
            for m in self.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.eval()
        return self

    def forward(self, x):
        return self.body((x - self.mean) / self.std)


class Attention(nn.Module):
    def __init__(self, d, heads, p):
        super().__init__()
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (nn.Linear(d, d) for _ in range(4))
        self.heads, self.p = heads, p

    def forward(self, q, k, v, mask=None):
        b, sq, d = q.shape
        split = lambda x: x.view(b, x.shape[1], self.heads, d // self.heads).transpose(1, 2)
        q, k, v = split(self.q_proj(q)), split(self.k_proj(k)), split(self.v_proj(v))
        p = self.p if self.training else 0.0
        if ATTN == "sdpa":
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        else:
            s = q @ k.transpose(-1, -2) / math.sqrt(d // self.heads)
            if mask is not None:
                s = s + mask
            y = F.dropout(s.softmax(-1), p, self.training) @ v
        return self.out_proj(y.transpose(1, 2).reshape(b, sq, d))


class FeedForward(nn.Module):
    def __init__(self, d, ff, p):
        super().__init__()
        self.linear1, self.linear2, self.drop = nn.Linear(d, ff), nn.Linear(ff, d), nn.Dropout(p)

    def forward(self, x):
        return self.linear2(self.drop(F.relu(self.linear1(x))))


class EncoderLayer(nn.Module):  # post-norm; positions added to queries and keys only
    def __init__(self, d, heads, ff, p):
        super().__init__()
        self.self_attn, self.ff = Attention(d, heads, p), FeedForward(d, ff, p)
        self.norm1, self.norm2, self.drop = nn.LayerNorm(d), nn.LayerNorm(d), nn.Dropout(p)

    def forward(self, x, pos, mask=None):
        qk = x + pos
        x = self.norm1(x + self.drop(self.self_attn(qk, qk, x, mask)))
        return self.norm2(x + self.drop(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, ff, p):
        super().__init__()
        self.self_attn, self.cross_attn = Attention(d, heads, p), Attention(d, heads, p)
        self.ff, self.drop = FeedForward(d, ff, p), nn.Dropout(p)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x, mem, mem_pos, qpos):
        qk = x + qpos
        x = self.norm1(x + self.drop(self.self_attn(qk, qk, x)))
        x = self.norm2(x + self.drop(self.cross_attn(x + qpos, mem + mem_pos, mem)))
        return self.norm3(x + self.drop(self.ff(x)))


def sine_1d(n, d):  # even channels sin(p / 10000^(2*(i//2)/d)), odd channels cos
    i = torch.arange(d)
    a = torch.arange(n, dtype=torch.float64)[:, None] / 10000 ** (2 * (i // 2) / d)
    return torch.where(i % 2 == 0, a.sin(), a.cos()).float()


def sine_2d(h, w, d):  # (h*w, d): first d/2 channels the row, the rest the column (DETR)
    half, eps = d // 2, 1e-6
    i = torch.arange(half)
    freq = 10000 ** (2 * (i // 2) / half)
    enc = lambda pos: torch.where(i % 2 == 0, (pos[:, None] / freq).sin(), (pos[:, None] / freq).cos())
    py = enc(torch.arange(1, h + 1, dtype=torch.float64) / (h + eps) * 2 * math.pi)
    px = enc(torch.arange(1, w + 1, dtype=torch.float64) / (w + eps) * 2 * math.pi)
    return torch.cat([py[:, None].expand(h, w, half), px[None].expand(h, w, half)], -1).reshape(h * w, d).float()


class Act(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c, d = c, c["hidden"]
        args = (d, c["heads"], c["feedforward"], c["dropout"])
        small = lambda *s: nn.Parameter(torch.randn(*s) * 0.02)
        self.backbone = Backbone(c["backbone"])
        stride = 32 if c["backbone"] == "ResNet18" else 2 ** (1 + len(c["backbone"]["Narrow"]["channels"]))
        fh, fw = c["image_height"], c["image_width"]
        for _ in range(int(math.log2(stride))):
            fh, fw = -(-fh // 2), -(-fw // 2)
        n1d = 2 + (c["language_dim"] > 0)
        self.img_proj = nn.Conv2d(self.backbone.channels, d, 1)
        self.camera_embed = small(c["cameras"], 1, d)
        self.state_proj = nn.Linear(c["state_dim"], d)
        self.language_proj = nn.Linear(c["language_dim"], d) if c["language_dim"] > 0 else None
        self.latent_proj = nn.Linear(c["latent"], d)
        self.pos_1d = small(n1d, d)
        self.register_buffer("img_pos", sine_2d(fh, fw, d))
        self.encoder = nn.ModuleList(EncoderLayer(*args) for _ in range(c["encoder_layers"]))
        self.decoder = nn.ModuleList(DecoderLayer(*args) for _ in range(c["decoder_layers"]))
        self.decoder_norm = nn.LayerNorm(d)
        self.queries = small(c["chunk"], d)
        self.action_head = nn.Linear(d, c["action_dim"])
        self.cvae_cls = small(1, 1, d)
        self.cvae_state_proj = nn.Linear(c["state_dim"], d)
        self.cvae_action_proj = nn.Linear(c["action_dim"], d)
        self.register_buffer("cvae_pos", sine_1d(c["chunk"] + 2, d)[None])
        self.cvae_encoder = nn.ModuleList(EncoderLayer(*args) for _ in range(c["cvae_layers"]))
        self.cvae_out = nn.Linear(d, 2 * c["latent"])

    def cvae(self, state, actions, pad):  # [CLS, state, actions], padded actions masked out
        b = state.shape[0]
        x = torch.cat([self.cvae_cls.expand(b, 1, -1), self.cvae_state_proj(state)[:, None],
                       self.cvae_action_proj(actions)], 1)
        mask = (torch.cat([torch.zeros(b, 2), pad], 1) * -1e9).view(b, 1, 1, -1)
        for layer in self.cvae_encoder:
            x = layer(x, self.cvae_pos, mask)
        mu, logvar = self.cvae_out(x[:, 0]).chunk(2, -1)
        return mu, logvar

    def decode(self, z, state, images, language):
        b, cams, _, h, w = images.shape
        d = self.c["hidden"]
        feat = self.img_proj(self.backbone(images.reshape(b * cams, 3, h, w)))
        img = feat.view(b, cams, d, -1).transpose(2, 3).reshape(b, -1, d)
        tokens = [self.latent_proj(z)[:, None], self.state_proj(state)[:, None]]
        lang_tok = None
        if self.language_proj is not None:
            l = language * language.shape[-1] ** 0.5 / language.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            lang_tok = self.language_proj(l)[:, None]
            tokens.append(lang_tok)
        x = torch.cat(tokens + [img], 1)
        img_pos = (self.img_pos[None] + self.camera_embed).reshape(-1, d)
        pos = torch.cat([self.pos_1d, img_pos], 0)[None]
        for layer in self.encoder:
            x = layer(x, pos)
        qpos = self.queries[None]
        y = qpos.expand(b, -1, -1)  # the decoder input is the learned queries (as the Rust model)
        if lang_tok is not None and self.c.get("language_in_queries", False):
            y = y + lang_tok  # the instruction in every query too (the cpu config)
        for layer in self.decoder:
            y = layer(y, x, pos, qpos)
        return self.action_head(self.decoder_norm(y))

    def loss(self, state, images, language, actions, pad):
        mu, logvar = self.cvae(state, actions, pad)
        z = mu + (0.5 * logvar).exp() * torch.randn_like(mu) if self.training else mu
        pred = self.decode(z, state, images, language)
        valid = (1 - pad)[..., None]
        l1 = ((pred - actions).abs() * valid).sum() / (valid.sum() * actions.shape[-1]).clamp(min=1)
        kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp())).sum(-1).mean()
        return l1 + self.c["beta"] * kl

    def predict(self, state, images, language):
        return self.decode(torch.zeros(state.shape[0], self.c["latent"]), state, images, language)


def inputs(c, b):
    lang = torch.randn(b, c["language_dim"]) if c["language_dim"] > 0 else None
    pad = torch.zeros(b, c["chunk"])
    pad[: b // 2, -c["chunk"] // 4:] = 1  # half the samples end inside the chunk
    return (torch.randn(b, c["state_dim"]), torch.rand(b, c["cameras"], 3, c["image_height"], c["image_width"]),
            lang, torch.randn(b, c["chunk"], c["action_dim"]), pad)


def median_ms(fn, warmup, runs):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def adamw_impl(opt):
    fused, foreach = opt.defaults.get("fused"), opt.defaults.get("foreach")
    if fused:
        return "fused"
    if foreach is None:  # what torch picks at step time
        from torch.optim.optimizer import _default_to_fused_or_foreach
        params = [p for g in opt.param_groups for p in g["params"]]
        _, foreach = _default_to_fused_or_foreach(params, differentiable=False, use_fused=False)
    return "foreach" if foreach else "for-loop"


def main():
    global ATTN
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("--infer-runs", type=int, default=10)
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--attn", choices=["sdpa", "naive"], default="sdpa")
    ap.add_argument("--fused", action="store_true", help="fused AdamW instead of torch's default")
    a = ap.parse_args()
    ATTN = a.attn
    torch.set_num_threads(2)
    torch.manual_seed(0)
    c = json.load(open(a.config))
    model = Act(c)
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    out = {}
    model.eval()
    with torch.inference_mode():
        for b in (1, 8):
            s, im, l, _, _ = inputs(c, b)
            out[f"infer_b{b}_ms"] = round(median_ms(lambda: model.predict(s, im, l), 3, a.infer_runs), 2)
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=c["lr"],
                            weight_decay=c["weight_decay"], fused=a.fused or None)
    batch = inputs(c, c["batch"])

    def step():
        opt.zero_grad(set_to_none=True)
        model.loss(*batch).backward()
        opt.step()

    out["train_step_ms"] = round(median_ms(step, 2, a.train_steps), 1)
    out["train_samples_s"] = round(c["batch"] * 1e3 / out["train_step_ms"], 2)
    out.update(params=params, torch=torch.__version__, threads=torch.get_num_threads(),
               adamw=adamw_impl(opt), attn=ATTN)
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
