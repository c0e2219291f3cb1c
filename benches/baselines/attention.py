"""Same-machine baseline for `cargo bench --bench head -- "gpu (forward|backward)/3300"`:
PyTorch's multi-head attention at the size of the paper's transformer layer (3300 tokens,
width 1024, 4 heads; in-projection, scaled dot-product attention, out-projection, no dropout),
forward without autograd and with it (keeping what the backward pass needs, as aegis's forward
does in training), and the backward pass as (forward + backward) - (forward with autograd), best
of REPEATS after one warm-up, on the threads torch picks (the machine's cores), with the CPU
instruction set its kernels dispatched to.

    pip install torch
    python3 benches/baselines/attention.py [REPEATS]
"""
import sys
import time

import torch

N, D, HEADS = 3300, 1024, 4


def best(f, repeats):
    f()
    seconds = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        seconds = min(seconds, time.perf_counter() - t)
    return seconds


def main():
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(D, HEADS, dropout=0.0)
    x = torch.randn(N, 1, D)
    with torch.no_grad():
        forward = best(lambda: mha(x, x, x, need_weights=False), repeats)
    xg = x.clone().requires_grad_(True)

    def with_grad():
        return mha(xg, xg, xg, need_weights=False)[0]

    def both():
        with_grad().sum().backward()

    forward_graph = best(with_grad, repeats)
    forward_backward = best(both, repeats)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{torch.backends.cpu.get_cpu_capability()}, attention {N} x {D}, {HEADS} heads: "
        f"forward {forward:.3f} s ({forward_graph:.3f} s with autograd), "
        f"backward {forward_backward - forward_graph:.3f} s "
        f"(forward + backward {forward_backward:.3f} s)"
    )


if __name__ == "__main__":
    main()
