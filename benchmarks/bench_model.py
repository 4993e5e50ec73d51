"""Benchmark the UFM presets: parameters, weights file size, CPU inference and training speed.

    .venv/bin/python benchmarks/bench_model.py                 # tiny (and base)
    .venv/bin/python benchmarks/bench_model.py --paper         # also build the paper preset (~1.2 GB RAM)
    .venv/bin/python benchmarks/bench_model.py --compare-attention   # linear vs sdpa for tiny
    .venv/bin/python benchmarks/bench_model.py --cuda          # FPS at 640x480 on the GPU

Inference per 512x512 pair = extract (backbone + coarse MIA, both images) + blockwise coarse matching
+ fine refinement of ``--fine-matches`` coarse matches (an untrained network's own match count says
nothing, so the fine workload is fixed). Times are wall clock: median and minimum of ``--repeat`` runs
after a warm-up; on a shared machine the minimum is the better estimate of the uncontended cost, and
the load average is printed with the numbers.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time


def timed(fn, repeat: int):
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), min(ts)


def flops(fn) -> int:
    """Floating-point operations of one call (matmuls/convolutions, as torch's FlopCounterMode counts)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return fc.get_total_flops()


def load() -> str:
    try:
        return "load average %.2f %.2f %.2f" % os.getloadavg()
    except OSError:  # pragma: no cover
        return "load average n/a"


def bench_preset(name, args, **overrides):
    import torch

    from ufm_coreg.model import UFM, UFMConfig, save_weights
    from ufm_coreg.model.coarse import coarse_matches_blockwise

    cfg = UFMConfig.preset(name, **overrides)
    torch.manual_seed(0)
    model = UFM(cfg).eval()
    n_params = sum(p.numel() for p in model.parameters())
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "w.pt")
        save_weights(path, model)
        size_mb = os.path.getsize(path) / 1e6
    label = name + ("" if not overrides else " " + ",".join(f"{k}={v}" for k, v in overrides.items()))
    print(f"[{label}] parameters {n_params:,}  weights file {size_mb:.2f} MB  "
          f"(L={cfg.n_layers}, M={cfg.n_pair_layers}, hidden {cfg.d_model}, attention {cfg.attention}/"
          f"{cfg.fine_attention}, {len(cfg.modalities)} modalities, {len(cfg.pairs)} pairs)")
    if args.no_speed or name == "paper" and not args.paper_speed:
        return
    s = args.size
    x = torch.rand(2, 1, s, s)
    m = args.fine_matches
    c = cfg.d_model
    with torch.inference_mode():
        feats = model.extract(x[:1], x[1:], ("optical", "sar"))
        hw = feats["hw0_c"]
        n = hw[0] * hw[1]
        g = torch.Generator().manual_seed(0)
        b_ids = torch.zeros(m, dtype=torch.long)
        i_ids = torch.randint(0, n, (m,), generator=g)
        j_ids = torch.randint(0, n, (m,), generator=g)
        te = timed(lambda: model.extract(x[:1], x[1:], ("optical", "sar")), args.repeat)
        tc = timed(lambda: coarse_matches_blockwise(feats["feat_c0"], feats["feat_c1"], 1 / (c * cfg.coarse_temperature),
                                                    cfg.match_threshold, hw, hw, cfg.border_rm), args.repeat)
        tf = timed(lambda: model.fine_predict(feats, b_ids, i_ids, j_ids), args.repeat)

        def full():
            f = model.extract(x[:1], x[1:], ("optical", "sar"))
            coarse_matches_blockwise(f["feat_c0"], f["feat_c1"], 1 / (c * cfg.coarse_temperature), cfg.match_threshold,
                                     hw, hw, cfg.border_rm)
            model.fine_predict(f, b_ids, i_ids, j_ids)

        tt = timed(full, args.repeat)
        gflop = flops(full) / 1e9
    print(f"  inference {s}x{s} pair, {m} fine matches, {torch.get_num_threads()} threads: total median "
          f"{tt[0]*1e3:.0f} ms (min {tt[1]*1e3:.0f}) = {1/tt[0]:.2f} pairs/s (best {1/tt[1]:.2f}); "
          f"extract {te[0]*1e3:.0f}/{te[1]*1e3:.0f}, coarse {tc[0]*1e3:.0f}/{tc[1]*1e3:.0f}, "
          f"fine {tf[0]*1e3:.0f}/{tf[1]*1e3:.0f} ms (median/min); {gflop:.1f} GFLOP per pair (load-independent)")
    if args.train and name != "paper":
        mt = UFM(cfg).train()
        opt = torch.optim.AdamW(mt.parameters(), 1e-4)
        bsz, ts = args.train_batch, args.train_size
        x0, x1 = torch.rand(bsz, 1, ts, ts), torch.rand(bsz, 1, ts, ts)
        nc = (ts // 8) ** 2
        gt = torch.zeros(bsz, nc, nc)
        gt[:, torch.arange(nc), torch.arange(nc)] = 1
        k = args.train_fine
        bb = torch.arange(bsz).repeat_interleave(k)
        ii = torch.randint(0, nc, (bsz * k,))

        def step():
            f = mt.extract(x0, x1, ("optical", "sar"))
            conf = mt.coarse_confidence(f).clamp(1e-6, 1 - 1e-6)
            loss_c = -(gt * conf.log() + (1 - gt) * (1 - conf).log()).mean()
            fine = mt.fine_predict(f, bb, ii, ii)
            loss_f = ((fine["kpts1"] - fine["kpts0"]).norm(dim=1) / fine["sigma2"]).mean()
            (loss_c + loss_f).backward()
            opt.step()
            opt.zero_grad(set_to_none=True)

        tr = timed(step, max(3, args.repeat // 2))
        gflop = flops(step) / 1e9
        print(f"  training step fwd+bwd+AdamW, batch {bsz} at {ts}x{ts}, {k} fine matches per image: median "
              f"{tr[0]*1e3:.0f} ms (min {tr[1]*1e3:.0f}); {gflop:.1f} GFLOP per step")


def bench_cuda(name, args):
    import torch

    from ufm_coreg.model import UFM, UFMConfig

    if not torch.cuda.is_available():
        print("--cuda: no CUDA device visible to torch")
        return
    model = UFM(UFMConfig.preset(name)).cuda().eval()
    x0 = torch.rand(1, 1, 480, 640, device="cuda")
    x1 = torch.rand(1, 1, 480, 640, device="cuda")
    dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16

    def run():
        with torch.inference_mode(), torch.autocast("cuda", dtype=dtype):
            model.match(x0, x1, ("optical", "sar"), threshold=0.0)
        torch.cuda.synchronize()

    med, best = timed(run, args.repeat * 2)
    print(f"[{name}] CUDA {torch.cuda.get_device_name()} 640x480, threshold 0 (all mutual NN refined), "
          f"{dtype}: {1/med:.1f} FPS (best {1/best:.1f})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paper", action="store_true", help="also construct the paper preset (params + file size)")
    ap.add_argument("--paper-speed", action="store_true", help="also time the paper preset on the CPU (slow)")
    ap.add_argument("--no-base", action="store_true")
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--compare-attention", action="store_true", help="tiny with linear vs sdpa attention")
    ap.add_argument("--cuda", action="store_true")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--fine-matches", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--no-train", dest="train", action="store_false")
    ap.add_argument("--train-batch", type=int, default=4)
    ap.add_argument("--train-size", type=int, default=256)
    ap.add_argument("--train-fine", type=int, default=64)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads or len(os.sched_getaffinity(0)))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; before: {load()}")
    bench_preset("tiny", args)
    if args.compare_attention:
        for att, fatt in (("sdpa", "sdpa"), ("linear", "linear")):
            bench_preset("tiny", args, attention=att, fine_attention=fatt)
    if not args.no_base:
        bench_preset("base", args)
    if args.paper:
        bench_preset("paper", args)
    if args.cuda:
        bench_cuda("tiny", args)
        bench_cuda("base", args)
    print(f"after: {load()}")


if __name__ == "__main__":
    main()
