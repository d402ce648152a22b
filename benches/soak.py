#!/usr/bin/env python3
r"""Soak runs (issue 16): hours of frames, memory sampled throughout, every frame accounted for.

    # the engine alone: `runtime bench` for 10 minutes, resident set sampled every 100 frames
    python3 benches/soak.py bench --runtime target/release/runtime \
        --model models/edge.int8.safetensors --data ../shared/data/graspnet_example \
        --seconds 600 --threads 1 --out /tmp/soak

    # the served pipeline: `runtime publish` at 30 Hz -> `runtime serve` -> `controller --log`
    python3 benches/soak.py serve --runtime target/release/runtime \
        --controller target/release/controller --model models/edge.int8.safetensors \
        --data ../shared/data/graspnet_example --seconds 600 --rate 30 --out /tmp/soak

    # crash and restart: the same pipeline, SIGKILL of serve, controller or publish at random
    # moments (each restarted after up to half a second)
    python3 benches/soak.py crash --seconds 300 --out /tmp/soak

All take the real GraspNet Kinect frame (depth.png, its workspace mask and intrinsics). Each
writes its raw record (JSON), prints a summary (JSON, one line) and draws a picture (SVG, no
plotting library needed): frame latency per 10-second window (p50 and p99) above, resident
memory below.

`serve` accounts for every published frame: each is either answered by a grasp frame or
counted as skipped by serve's newest-frame policy (serve's own count, printed when it stops),
and the controller's log shows which ones it received. Serve's resident set is read from
/proc/PID/status once a second.

`crash` reports, per kind of victim, how long the pipeline took to deliver a grasp frame again
after the restart (`pickup_s`), the longest silence at the controller while nothing was dead
(`longest_gap_outside_kills_s`: the survivors never block), how many different grasp sets
answered the one repeated camera frame (`distinct_grasp_sets`: 1 when a restarted serve
publishes the same grasps), and how many iceoryx2 files of the run's own prefix exist after each
restart (`ipc_files_after_restart`: bounded when stale files of dead processes are cleaned up).
"""
import argparse
import json
import glob
import os
import random
import re
import signal
import subprocess
import sys
import time

INTRINSICS = "631.54864502,631.20751953,638.43517329,366.49904066"
WINDOW_S = 10.0


def nearest_rank(sorted_values, p):
    """The runtime's percentile rule (`bench::percentile`): nearest rank."""
    n = len(sorted_values)
    if n == 0:
        return float("nan")
    k = min(max(int(-(-p / 100.0 * n // 1)), 1), n)
    return sorted_values[k - 1]


def windows(times_s, values):
    """Per-window (start, p50, p99) of values stamped with times in seconds."""
    out = {}
    for t, v in zip(times_s, values):
        out.setdefault(int(t // WINDOW_S), []).append(v)
    rows = []
    for w in sorted(out):
        vs = sorted(out[w])
        rows.append((w * WINDOW_S, nearest_rank(vs, 50), nearest_rank(vs, 99)))
    return rows


def resident_bytes(pid):
    """VmRSS, and its anonymous (heap, stacks) and shared-memory (iceoryx2 pools) parts, in bytes."""
    want = {"VmRSS:": "rss", "RssAnon:": "anon", "RssShmem:": "shmem"}
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key = line.split(":")[0] + ":"
                if key in want:
                    out[want[key]] = int(line.split()[1]) * 1024
    except OSError:
        return None
    return out if "rss" in out else None


def svg(path, title, latency_rows, latency_label, rss_points):
    """Two stacked panels: latency windows (p50, p99) and resident MB, against seconds."""
    w, h, pad, gap = 900, 520, 60, 40
    ph = (h - 2 * pad - gap) / 2
    t_end = max([r[0] + WINDOW_S for r in latency_rows] + [p[0] for p in rss_points] + [1.0])

    def x(t):
        return pad + (w - 2 * pad) * t / t_end

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
             f'font-family="sans-serif" font-size="12">',
             f'<rect width="{w}" height="{h}" fill="white"/>',
             f'<text x="{w / 2}" y="20" text-anchor="middle" font-size="14">{title}</text>']

    def panel(top, series, unit, colors, names):
        vals = [v for s in series for _, v in s]
        lo, hi = 0.0, max(vals + [1e-9]) * 1.1

        def y(v):
            return top + ph - ph * (v - lo) / (hi - lo)

        parts.append(f'<rect x="{pad}" y="{top}" width="{w - 2 * pad}" height="{ph}" '
                     f'fill="none" stroke="#888"/>')
        for i in range(5):
            v = lo + (hi - lo) * i / 4
            parts.append(f'<text x="{pad - 6}" y="{y(v) + 4}" text-anchor="end">{v:.3g}</text>')
            parts.append(f'<line x1="{pad}" x2="{w - pad}" y1="{y(v)}" y2="{y(v)}" stroke="#eee"/>')
        parts.append(f'<text x="14" y="{top + ph / 2}" transform="rotate(-90 14 {top + ph / 2})" '
                     f'text-anchor="middle">{unit}</text>')
        for s, c, n, k in zip(series, colors, names, range(len(series))):
            pts = " ".join(f"{x(t):.1f},{y(v):.1f}" for t, v in s)
            parts.append(f'<polyline fill="none" stroke="{c}" stroke-width="1.5" points="{pts}"/>')
            parts.append(f'<text x="{w - pad - 5}" y="{top + 16 + 14 * k}" text-anchor="end" '
                         f'fill="{c}">{n}</text>')

    mid = lambda r: r[0] + WINDOW_S / 2  # noqa: E731
    panel(pad, [[(mid(r), r[1]) for r in latency_rows], [(mid(r), r[2]) for r in latency_rows]],
          latency_label, ["#1f77b4", "#d62728"], [f"p50 per {WINDOW_S:.0f} s", f"p99 per {WINDOW_S:.0f} s"])
    panel(pad + ph + gap, [[(t, b / 1e6) for t, b in rss_points]], "resident MB", ["#2ca02c"],
          ["resident set"])
    for i in range(6):
        t = t_end * i / 5
        parts.append(f'<text x="{x(t)}" y="{h - pad + 18}" text-anchor="middle">{t:.0f} s</text>')
    parts.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(parts))


def frame_args(data):
    return ["--intrinsics", INTRINSICS, "--workspace-mask", os.path.join(data, "workspace_mask.png")]


def run_bench(a):
    cmd = [a.runtime, "bench", "--model", a.model, "--input", os.path.join(a.data, "depth.png"),
           *frame_args(a.data), "--seconds", str(a.seconds), "--frames", str(a.max_frames),
           "--rss-every", str(a.rss_every), "--threads", str(a.threads), "--json"]
    print(" ".join(cmd), file=sys.stderr)
    d = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    with open(os.path.join(a.out, "soak-bench.json"), "w") as f:
        json.dump(d, f)
    times, t = [], 0.0
    for ms in d["frame_ms"]:
        times.append(t)
        t += ms / 1e3
    rss = [(s[1], s[2]) for s in d["rss_samples"]]
    after_warmup = [b for s, b in rss if s >= a.settle]
    summary = {
        "cpu": d["cpu"], "kernel_path": d["kernel_path"], "threads": d["threads"],
        "frames": d["frames"], "seconds": d["measured_seconds"], "total_ms": d["total_ms"],
        "allocations_per_frame": d["allocations_per_frame"],
        "rss_first_mb": rss[0][1] / 1e6, "rss_last_mb": rss[-1][1] / 1e6,
        "rss_growth_mb": d["rss_growth_bytes"] / 1e6,
        f"rss_growth_after_{a.settle:.0f}s_mb": (max(after_warmup) - after_warmup[0]) / 1e6
        if after_warmup else None,
    }
    svg(os.path.join(a.out, "soak-bench.svg"),
        f"runtime bench, {d['frames']} frames in {d['measured_seconds']:.0f} s, "
        f"{d['threads']} thread(s), {d['cpu']}", windows(times, d["frame_ms"]), "frame ms", rss)
    print(json.dumps(summary))


def growth(values):
    """MB from the first of the values to the largest (None without values)."""
    values = [v for v in values if v is not None]
    return (max(values) - values[0]) / 1e6 if values else None


def serve_cmd(a, service):
    """`runtime serve` on the Kinect frame's depth service, as every run here starts it."""
    return [a.runtime, "serve", "--model", a.model, "--service", service, "--input", "depth",
            "--workspace-mask", os.path.join(a.data, "workspace_mask.png"), "--nms", "--top", "10"]


def publish_cmd(a, service, count, *extra):
    """`runtime publish` of the Kinect depth frame `count` times at `a.rate`."""
    return [a.runtime, "publish", "--input", os.path.join(a.data, "depth.png"), "--intrinsics",
            INTRINSICS, "--as-depth", "--service", service, "--rate", str(a.rate),
            "--count", str(count), *extra]


def controller_cmd(a, service, log_path):
    return [a.controller, "--service", service, "--log", log_path]


def run_serve(a):
    service = f"soak{os.getpid()}"
    count = int(a.seconds * a.rate)
    serve = subprocess.Popen(serve_cmd(a, service), stderr=subprocess.PIPE, text=True)
    log_path = os.path.join(a.out, "soak-serve-controller.jsonl")
    controller = subprocess.Popen(controller_cmd(a, service, log_path), stdout=subprocess.PIPE,
                                  text=True)
    time.sleep(1.0)
    publish = subprocess.Popen(publish_cmd(a, service, count, "--linger", "2"))
    t0 = time.time()
    rss, parts = [], []
    while publish.poll() is None:
        b = resident_bytes(serve.pid)
        if b is not None:
            rss.append((time.time() - t0, b["rss"]))
            parts.append((time.time() - t0, b.get("anon"), b.get("shmem")))
        time.sleep(1.0)
    time.sleep(2.0)
    for p in (serve, controller):
        p.send_signal(signal.SIGINT)
    serve_err = serve.communicate(timeout=30)[1]
    ctl_out = controller.communicate(timeout=30)[0]
    m = re.search(r"served (\d+) frames, skipped (\d+), rejected (\d+)", serve_err)
    if not m or publish.returncode != 0:
        sys.exit(f"serve or publish failed:\n{serve_err}")
    served, skipped, rejected = map(int, m.groups())
    stats = json.loads(ctl_out.strip().splitlines()[-1])
    recs = [json.loads(l) for l in open(log_path)]
    t_first = recs[0]["t_ns"] if recs else 0
    times = [(r["t_ns"] - t_first) / 1e9 for r in recs]
    e2e = [r["end_to_end_ms"] for r in recs]
    compute = sorted(r["compute_ms"] for r in recs)
    sources = [r["source_seq"] for r in recs]
    after = [b for t, b in rss if t >= a.settle]
    summary = {
        "published": count, "rate_hz": a.rate, "served": served, "skipped_by_serve": skipped,
        "rejected": rejected, "unaccounted": count - served - skipped - rejected,
        "controller_frames": stats["frames"], "controller_missed": stats["missed"],
        "distinct_source_frames_received": len(set(sources)),
        "end_to_end_ms": stats["end_to_end_ms"], "ipc_us": stats["ipc_us"],
        "compute_ms": {"p50": nearest_rank(compute, 50), "p99": nearest_rank(compute, 99)},
        "serve_rss_first_mb": rss[0][1] / 1e6 if rss else None,
        "serve_rss_last_mb": rss[-1][1] / 1e6 if rss else None,
        f"serve_rss_growth_after_{a.settle:.0f}s_mb": (max(after) - after[0]) / 1e6 if after else None,
        f"serve_anon_growth_after_{a.settle:.0f}s_mb": growth([p[1] for p in parts if p[0] >= a.settle]),
        f"serve_shmem_growth_after_{a.settle:.0f}s_mb": growth([p[2] for p in parts if p[0] >= a.settle]),
        "loadavg": open("/proc/loadavg").read().split()[:3],
    }
    with open(os.path.join(a.out, "soak-serve.json"), "w") as f:
        json.dump({"summary": summary, "rss": rss, "anon_shmem": parts}, f)
    svg(os.path.join(a.out, "soak-serve.svg"),
        f"publish {a.rate:g} Hz -> serve -> controller, {count} frames over {a.seconds:.0f} s",
        windows(times, e2e), "end-to-end ms", rss)
    print(json.dumps(summary))


class Pipeline:
    """publish -> serve -> controller on one service; any of them can be killed and restarted."""

    def __init__(self, a):
        self.a = a
        self.service = f"crash{os.getpid()}"
        self.prefix = f"soak{os.getpid()}_"
        self.env = dict(os.environ, ECONGRASP_IPC_PREFIX=self.prefix)
        self.logs = []
        self.procs = {}

    def start(self, name):
        a = self.a
        if name == "serve":
            cmd = serve_cmd(a, self.service)
        elif name == "controller":
            self.logs.append(os.path.join(a.out, f"crash-controller-{len(self.logs)}.jsonl"))
            cmd = controller_cmd(a, self.service, self.logs[-1])
        else:
            cmd = publish_cmd(a, self.service, 10**9, "--wait-subscriber", "30")
        self.procs[name] = subprocess.Popen(cmd, env=self.env, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL)

    def ipc_files(self):
        return len(glob.glob(f"/dev/shm/{self.prefix}*") + glob.glob(f"/tmp/iceoryx2/**/{self.prefix}*",
                                                                     recursive=True))


def run_crash(a):
    rng = random.Random(a.seed)
    p = Pipeline(a)
    for name in ("serve", "controller", "publish"):
        p.start(name)
    time.sleep(3.0)
    events = []
    t_end = time.time() + a.seconds
    while time.time() < t_end:
        time.sleep(rng.uniform(2.0, 6.0))
        victim = rng.choice(["serve", "controller", "publish"])
        killed = time.time_ns()
        p.procs[victim].kill()
        p.procs[victim].wait()
        time.sleep(rng.uniform(0.0, 0.5))
        restarted = time.time_ns()
        p.start(victim)
        time.sleep(1.5)
        events.append({"victim": victim, "killed_ns": killed, "restarted_ns": restarted,
                       "ipc_files": p.ipc_files()})
    time.sleep(2.0)
    for proc in p.procs.values():
        proc.send_signal(signal.SIGINT)
    for proc in p.procs.values():
        proc.wait(timeout=30)
    recs = []
    for path in p.logs:
        with open(path) as f:
            for line in f:
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # the line a killed controller was writing
    recs.sort(key=lambda r: r["t_ns"])
    stamps = [r["t_ns"] for r in recs]
    pickups = {}
    for e in events:
        after = next((t for t in stamps if t > e["restarted_ns"]), None)
        pickups.setdefault(e["victim"], []).append(
            None if after is None else (after - e["restarted_ns"]) / 1e9)
    # Silences at the controller that no kill explains (kill .. restart + 1.5 s).
    down = [(e["killed_ns"], e["restarted_ns"] + int(1.5e9)) for e in events]
    gap = 0.0
    for t0, t1 in zip(stamps, stamps[1:]):
        if not any(k <= t1 and t0 <= r for k, r in down):
            gap = max(gap, (t1 - t0) / 1e9)
    summary = {
        "seconds": a.seconds, "rate_hz": a.rate, "kills": len(events),
        "kills_by_victim": {v: len(ts) for v, ts in pickups.items()},
        "pickup_s": {v: {"p50": nearest_rank(sorted(t for t in ts if t is not None), 50),
                         "max": max((t for t in ts if t is not None), default=None),
                         "never": sum(t is None for t in ts)} for v, ts in pickups.items()},
        "grasp_frames_received": len(recs),
        "longest_gap_outside_kills_s": gap,
        "distinct_grasp_sets": len({r["grasps_hash"] for r in recs if r["grasps"] > 0}),
        "ipc_files_after_restart": {"min": min(e["ipc_files"] for e in events),
                                    "max": max(e["ipc_files"] for e in events)} if events else None,
        "ipc_files_after_stop": p.ipc_files(),
    }
    with open(os.path.join(a.out, "crash.json"), "w") as f:
        json.dump({"summary": summary, "events": events}, f)
    print(json.dumps(summary))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    for name in ("bench", "serve", "crash"):
        p = sub.add_parser(name)
        p.add_argument("--runtime", default="target/release/runtime")
        p.add_argument("--model", default="models/edge.int8.safetensors")
        p.add_argument("--data", default="../shared/data/graspnet_example")
        p.add_argument("--seconds", type=float, default=600)
        p.add_argument("--settle", type=float, default=30,
                       help="seconds after which memory must not grow (warm-up)")
        p.add_argument("--out", default=".")
    b = sub.choices["bench"]
    b.add_argument("--threads", type=int, default=1)
    b.add_argument("--rss-every", type=int, default=100)
    b.add_argument("--max-frames", type=int, default=100_000)
    s = sub.choices["serve"]
    s.add_argument("--controller", default="target/release/controller")
    s.add_argument("--rate", type=float, default=30)
    c = sub.choices["crash"]
    c.add_argument("--controller", default="target/release/controller")
    c.add_argument("--rate", type=float, default=30)
    c.add_argument("--seed", type=int, default=0, help="seed of the kill schedule")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    {"bench": run_bench, "serve": run_serve, "crash": run_crash}[a.mode](a)


if __name__ == "__main__":
    main()
