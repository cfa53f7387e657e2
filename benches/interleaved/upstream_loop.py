#!/usr/bin/env python
"""The upstream side of benches/interleaved/run.sh: builds one upstream PyTorch model as
../shared/tools/upstream-bench/upstream_bench.py does (random weights, fp32, 2 threads, the
same inputs), keeps it loaded, and times one forward per line read from stdin, printing
`upstream SECONDS` after each (`ready` once built).

    upstream_loop.py UPSTREAM_BENCH_DIR dinov2|decoder
"""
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
    elif which == "decoder":
        tm = ue.setup_trellis()
        torch.manual_seed(0)
        model = tm.SparseStructureDecoder(**ub.DEC_L).eval()
        ub.vae_randomise(torch, model)
        z = torch.randn(1, 8, 16, 16, 16, generator=torch.Generator().manual_seed(2))

        def fwd():
            return model(z)
    else:
        sys.exit("usage: upstream_loop.py UPSTREAM_BENCH_DIR dinov2|decoder")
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
