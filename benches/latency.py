#!/usr/bin/env python3
r"""Side-by-side `runtime bench` rounds: every model x kernel path x thread count, in rotating
order, then one Markdown table of the per-round p50/p99, peak RSS and allocations.

    python3 benches/latency.py --runtime target/release/runtime --data ../shared/data/graspnet_example \
        --model models/edge.int8.safetensors --model /tmp/paper-int8.safetensors \
        --model /tmp/paper-f32.safetensors --kernels amx,avx512 --threads 1,2 --rounds 3

f32 models run on the AVX-512 f32 kernel whatever the int8 path, so they are run once per
thread count. Every run's JSON goes to --out (one line each, with every frame's wall and CPU
time) for later reading.

Each run measures 100 frames by default: the bench's p99 is nearest-rank, so with fewer than 100
frames it is the slowest frame. One unrecorded run comes first (--warmup-runs), because the first
process after an idle spell on a virtual machine runs slower than the rest.

Each run also passes `--host-probe`: before every frame the bench times two fixed workloads on
every thread (about 1 ms each, no memory traffic), vector multiply-adds and a scalar dependency
chain. Their p99/p50 is the host's own jitter in that run, and the table counts the slow frames
(over 1.3 × the run's p50) that had a slow probe (over 1.15 × its median) just before or after
them: those frames were slowed by the CPU under the process, not by their own work. A slow
vector probe with a steady scalar one points at a sibling hyperthread busy with vector work; both
slow, at a CPU taken away or clocked down. `--no-host-probe` leaves the probes out.
"""
import statistics
import argparse
import json
import os
import subprocess
import sys

INTRINSICS = "631.54864502,631.20751953,638.43517329,366.49904066"


def bench(args, model, kernel, threads):
    cmd = [args.runtime, "bench", "--model", model,
           "--input", os.path.join(args.data, "depth.png"), "--intrinsics", INTRINSICS,
           "--workspace-mask", os.path.join(args.data, "workspace_mask.png"),
           "--frames", str(args.frames), "--warmup", "2", "--all-seeds",
           "--threads", str(threads), "--json"] + (["--host-probe"] if args.host_probe else [])
    env = dict(os.environ, ECONGRASP_KERNEL=kernel)
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runtime", required=True)
    p.add_argument("--data", required=True, help="the GraspNet example frame folder")
    p.add_argument("--model", action="append", required=True)
    p.add_argument("--kernels", default="amx,avx512")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--warmup-runs", type=int, default=1, help="unrecorded runs of the first config")
    p.add_argument("--out", default="latency.jsonl")
    p.add_argument("--svg", help="also draw every run's frame times (wall and CPU) into this SVG file")
    p.add_argument("--no-host-probe", dest="host_probe", action="store_false",
                   help="do not time the bench's host probe between frames (see slow_frames)")
    args = p.parse_args()
    configs = []
    for m in args.model:
        kernels = args.kernels.split(",")
        if "f32" in os.path.basename(m):
            kernels = kernels[:1]
        for k in kernels:
            for t in args.threads.split(","):
                configs.append((m, k, int(t)))
    runs = {c: [] for c in configs}
    for _ in range(args.warmup_runs):
        bench(args, *configs[0])
    with open(args.out, "w") as f:
        for r in range(args.rounds):
            for c in configs[r % len(configs):] + configs[:r % len(configs)]:
                d = bench(args, *c)
                d["round"] = r
                runs[c].append(d)
                f.write(json.dumps(d) + "\n")
                print(f"round {r + 1}: {os.path.basename(c[0])} {d['kernel_path']} {c[2]}t "
                      f"p50 {d['total_ms']['p50']:.1f} ms (load {d['loadavg'][0]:.2f})", file=sys.stderr)
    print("| model | kernels | threads | p50 ms, per round | p50 median | p99/p50, per round | "
          "rounds p99 ≤ 1.3×p50 | probe p99/p50 vector, scalar, per round | "
          "slow frames: with a slow probe (vector, scalar) | "
          "peak RSS MB | limit MB | allocations/frame | load (1 min) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (m, _, t), ds in runs.items():
        slow = [slow_frames(d) for d in ds]
        print("| %s | %s | %d | %s | %.1f | %s | %d / %d | %s | %s | %.1f | %.1f | %d | %s |" % (
            os.path.basename(m), ds[0]["kernel_path"], t,
            " / ".join("%.1f" % d["total_ms"]["p50"] for d in ds),
            statistics.median(d["total_ms"]["p50"] for d in ds),
            " / ".join("%.2f" % d["p99_over_p50"] for d in ds),
            sum(d["p99_over_p50"] <= 1.3 for d in ds), len(ds),
            " / ".join("%.2f, %.2f" % (probe_ratio(d, "probe"), probe_ratio(d, "probe_scalar"))
                       for d in ds) if args.host_probe else "–",
            "%d: %d, %d" % tuple(sum(x[j] for x in slow) for j in range(3)) if args.host_probe else "–",
            max(d["peak_rss_bytes"] for d in ds) / 1e6, ds[0]["rss_limit_bytes"] / 1e6,
            max(d["allocations_per_frame"] for d in ds),
            " ".join("%.2f" % d["loadavg"][0] for d in ds)))
    if args.host_probe:
        print()
        print(quiet_rounds(runs))
    if args.svg:
        with open(args.svg, "w") as f:
            f.write(frames_svg(runs))


def probe_ratio(d, part):
    """p99 / p50 of one part of the run's host probe (nearest rank, as the bench's own)."""
    s = d[part + "_summary_ms"]
    return s["p99"] / s["p50"]


def quiet_rounds(runs, quiet=1.15, target=1.3):
    """One line: of all runs, how many had a quiet host (both probe parts' p99/p50 ≤ quiet) and
    how many of those met p99 ≤ target × p50, against the same count for the other runs."""
    q = [d for ds in runs.values() for d in ds
         if max(probe_ratio(d, "probe"), probe_ratio(d, "probe_scalar")) <= quiet]
    n = [d for ds in runs.values() for d in ds
         if max(probe_ratio(d, "probe"), probe_ratio(d, "probe_scalar")) > quiet]
    met = lambda ds: sum(d["p99_over_p50"] <= target for d in ds)
    return (f"Runs with a quiet host (both probes' p99/p50 ≤ {quiet}): {len(q)}, of which {met(q)} "
            f"met p99 ≤ {target} × p50; the other {len(n)} runs: {met(n)} met it.")


def slow_frames(d):
    """(frames slower than 1.3 × the run's p50, how many of them had the vector probe, and how
    many the scalar probe, slower than 1.15 × its median right before or after them), as the
    bench counts them (`slow_frames`). When a probe is slow too, the CPU under the process was
    slow, not the frame's own work."""
    s = d.get("slow_frames")
    if not s:
        return 0, 0, 0
    return s["frames"], s["next_to_slow_vector_probe"], s["next_to_slow_scalar_probe"]


def frames_svg(runs):
    """One panel per configuration: each round's frame times in order (wall solid, the process's
    CPU time per thread dashed, the host probe before each frame as dots, scaled so that its
    median is the round's p50), on a shared millisecond axis per panel, with the p50 target
    ratio line at 1.3 × the median p50. Plain SVG, so no plotting library is needed."""
    w, h, pad = 900, 170, 40
    colours = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"]
    panels = []
    for n, ((m, _, t), ds) in enumerate(runs.items()):
        y0 = n * (h + pad) + pad
        frames = max(len(d["frame_ms"]) for d in ds)
        med = statistics.median(d["total_ms"]["p50"] for d in ds)
        top = max(max(d["frame_ms"]) for d in ds) * 1.05
        x = lambda i: 60 + i * (w - 80) / max(frames - 1, 1)
        y = lambda v: y0 + h - v / top * h
        parts = [f'<text x="60" y="{y0 - 8}" font-size="13">{os.path.basename(m)} · '
                 f'{ds[0]["kernel_path"]} · {t} thread(s) · median p50 {med:.1f} ms · '
                 f'dashed: CPU time / threads · dots: host probe, scaled to the p50</text>',
                 f'<rect x="60" y="{y0}" width="{w - 80}" height="{h}" fill="none" stroke="#999"/>']
        for v in (med, 1.3 * med):
            parts.append(f'<line x1="60" x2="{w - 20}" y1="{y(v):.1f}" y2="{y(v):.1f}" '
                         f'stroke="#555" stroke-dasharray="2,3"/><text x="8" y="{y(v) + 4:.1f}" '
                         f'font-size="11">{v:.0f} ms</text>')
        for r, d in enumerate(ds):
            c = colours[r % len(colours)]
            wall = " ".join(f"{x(i):.1f},{y(v):.1f}" for i, v in enumerate(d["frame_ms"]))
            cpu = " ".join(f"{x(i):.1f},{y(v / t):.1f}" for i, v in enumerate(d["frame_cpu_ms"]))
            parts.append(f'<polyline points="{wall}" fill="none" stroke="{c}" stroke-width="1"/>')
            parts.append(f'<polyline points="{cpu}" fill="none" stroke="{c}" stroke-width="1" '
                         f'stroke-dasharray="3,2" opacity="0.6"/>')
            if d.get("probe_ms"):
                # The probe scaled so that its median sits on the run's p50: a host slowdown
                # lifts both lines together.
                k = d["total_ms"]["p50"] / statistics.median(d["probe_ms"])
                dots = "".join(f"M{x(i):.1f},{y(min(v * k, top)):.1f}h0"
                               for i, v in enumerate(d["probe_ms"]))
                parts.append(f'<path d="{dots}" stroke="{c}" stroke-width="2.6" '
                             f'stroke-linecap="round"/>')
        panels.append("\n".join(parts))
    total = len(runs) * (h + pad) + pad
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{total}" '
            f'font-family="sans-serif"><rect width="100%" height="100%" fill="white"/>\n'
            + "\n".join(panels) + "\n</svg>\n")


if __name__ == "__main__":
    main()
