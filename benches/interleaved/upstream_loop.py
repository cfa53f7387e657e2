#!/usr/bin/env python
"""The upstream side of benches/interleaved/run.sh: builds one upstream PyTorch model as
../shared/tools/upstream-bench/upstream_bench.py does (random weights, fp32, 2 threads, the
same inputs), keeps it loaded, and times one forward per line read from stdin, printing
`upstream SECONDS` after each (`ready` once built).

    upstream_loop.py UPSTREAM_BENCH_DIR dinov2|decoder|dinov2-linears|dinov2-attention

The two op-level modes mirror examples/forward_loop.rs's: 24 blocks' worth of DINOv2 ViT-L's
four linears as its Block calls them (qkv; x + ls * proj(x); gelu(fc1(x)); x + ls * fc2(f)), or
of its attention as dinov2/layers/attention.py calls sdpa (reshape, unbind, transpose, sdpa,
transpose back, contiguous), each block with its own tensors.
"""
import os
import sys
import time


def main():
    bench_dir, which = sys.argv[1], sys.argv[2]
    sys.path.insert(0, bench_dir)
    import torch
    import torch.nn.functional as F
    import upstream_bench as ub
    import upstream_env as ue
    torch.set_num_threads(2)
    if which == "dinov2":
        ue.setup_dinov2()
        from dinov2.hub.backbones import dinov2_vitl14_reg
        torch.manual_seed(0)
        model = dinov2_vitl14_reg(pretrained=False).eval()
        img = torch.rand(1, 3, 518, 518, generator=torch.Generator().manual_seed(2))
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        img = (img - mean) / std

        def fwd():
            f = model(img, is_training=True)["x_prenorm"]
            return F.layer_norm(f, f.shape[-1:])
    elif which == "dinov2-linears":
        torch.manual_seed(0)
        m, d, h = 1374, 1024, 4096

        def w(o, i):
            return torch.randn(o, i) / i ** 0.5

        blocks = [([w(3 * d, d), w(d, d), w(h, d), w(d, h)],
                   [torch.full((3 * d,), 0.01), torch.full((d,), 0.01), torch.full((h,), 0.01)])
                  for _ in range(24)]
        ls = torch.full((d,), 0.1)
        x0 = torch.randn(1, m, d)

        only = os.environ.get("ONLY")
        if only:
            s = ["qkv", "proj", "fc1", "fc2"].index(only)
            inp = torch.randn(1, m, h) if s == 3 else x0

        def fwd():
            if only:
                for ws, bs in blocks:
                    F.linear(inp, ws[s], bs[[0, 1, 2, 1][s]])
                return None
            x = F.linear(x0, blocks[0][0][1])
            for (qkv, proj, fc1, fc2), (bq, bd, bh) in blocks:
                F.linear(x, qkv, bq)
                x = x + ls * F.linear(x, proj, bd)
                f = F.gelu(F.linear(x, fc1, bh))
                x = x + ls * F.linear(f, fc2, bd)
            return x
    elif which == "dinov2-attention":
        n = 1374
        qkvs = [torch.randn(1, n, 3072, generator=torch.Generator().manual_seed(100 + b))
                for b in range(24)]

        def fwd():
            for qkv in qkvs:
                q, k, v = torch.unbind(qkv.reshape(1, n, 3, 16, 64), 2)
                q, k, v = [t.transpose(1, 2) for t in (q, k, v)]
                o = F.scaled_dot_product_attention(q, k, v)
                o.transpose(1, 2).contiguous().view(1, n, 1024)
    elif which == "decoder":
        tm = ue.setup_trellis()
        torch.manual_seed(0)
        model = tm.SparseStructureDecoder(**ub.DEC_L).eval()
        ub.vae_randomise(torch, model)
        z = torch.randn(1, 8, 16, 16, 16, generator=torch.Generator().manual_seed(2))

        def fwd():
            return model(z)
    else:
        sys.exit("usage: upstream_loop.py UPSTREAM_BENCH_DIR dinov2|decoder|dinov2-linears|dinov2-attention")
    print("ready", flush=True)
    with torch.no_grad():
        for line in sys.stdin:
            if line.strip() == "quit":
                break
            t0 = time.perf_counter()
            fwd()
            print(f"upstream {time.perf_counter() - t0:.3f}", flush=True)


if __name__ == "__main__":
    main()
