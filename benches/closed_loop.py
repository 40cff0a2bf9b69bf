"""One closed-loop key frame, timed by part: the LiDAR ray cast of the four agents
(``World.frame``), the Driver's sample (history, crop, map cells, route), the model's forward
and decoding (``Driver`` latency), and the five 10 Hz world steps to the next key frame (tracker,
bicycle model, the reacting traffic, the collision and drivable checks). Issue 21's goal: a key
frame in at most 0.3 s on this 2-core machine with the demo config (so 100 episodes of 15 s run
in 15 minutes). Medians over every key frame of ``--episodes`` episodes.

    PYTHONPATH=python python benches/closed_loop.py [--checkpoint CKPT] [--episodes 3]

Without ``--checkpoint`` the demo config's model is untrained (the same computation; its
detections' count may differ). Writes the "closed loop" section of RESULTS.md (``--no-write``:
print only).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _results import machine, write_section  # noqa: E402
from riskmm.drive import Driver, World  # noqa: E402
from riskmm.drive.closed_loop import episode_scenes, synth_for_drive  # noqa: E402
from riskmm.drive.world import KEY_STEP, Tracker, plan_to_world  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--horizon-s", type=float, default=8.0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        driver = Driver.from_checkpoint(args.checkpoint, device="cpu")
    else:
        from riskmm.config import load_config
        from riskmm.models import build_model

        cfg = load_config("demo")
        torch.manual_seed(0)
        driver = Driver(build_model(cfg), cfg, "cpu")
    synth = synth_for_drive()
    parts: dict[str, list[float]] = {"ray cast": [], "sample": [], "model": [], "world": []}
    total = []
    for sc in episode_scenes(args.episodes, 1000):
        w = World(sc["kind"], sc["seed"], sc["index"], synth)
        vmap = w.net.vector_map()
        tracker = Tracker(w.wheelbase)
        driver.reset()
        real_sample = driver._sample

        def timed_sample(*a, real_sample=real_sample, **k):
            t = time.perf_counter()
            out = real_sample(*a, **k)
            parts["sample"].append(time.perf_counter() - t)
            return out

        driver._sample = timed_sample
        for step in range(int(round(args.horizon_s / 0.1))):
            if step % KEY_STEP == 0:
                t_key = time.perf_counter()
                frame = w.frame(vmap)
                parts["ray cast"].append(time.perf_counter() - t_key)
                d = driver.step(frame)
                parts["model"].append(d.latency_ms / 1000.0)
                tracker.set_plan(plan_to_world(d.plan, w.state), w.time)
                t_world = time.perf_counter()
            rec = w.step(tracker.control(w.state, w.time))
            if step % KEY_STEP == KEY_STEP - 1 or rec.collision or rec.off_road:
                parts["world"].append(time.perf_counter() - t_world)
                total.append(time.perf_counter() - t_key)
            if rec.collision or rec.off_road:
                break
        driver._sample = real_sample
    med = {k: 1000 * statistics.median(v) for k, v in parts.items() if v}
    tot = 1000 * statistics.median(total)
    lines = [
        "## closed loop: one key frame, timed by part (issue 21)",
        "",
        f"Command: `PYTHONPATH=python python benches/closed_loop.py"
        f"{' --checkpoint ' + args.checkpoint if args.checkpoint else ''} --episodes "
        f"{args.episodes}` ({machine()}). Demo config"
        f"{'' if args.checkpoint else ' (untrained weights)'}, the demo's LiDARs (16 beams × 512 "
        f"azimuths, 4 agents), {len(total)} key frames of {args.episodes} episodes of "
        f"{args.horizon_s:g} s; medians, ms per key frame:",
        "",
        "| ray cast (4 agents) | sample | model (forward + decode) | 5 world steps | key frame |",
        "|---|---|---|---|---|",
        f"| {med['ray cast']:.1f} | {med['sample']:.1f} | {med['model']:.1f} | {med['world']:.1f} "
        f"| {tot:.1f} |",
        "",
        f"Goal ≤ 300 ms per key frame: {'met' if tot <= 300 else 'MISSED'} ({tot:.0f} ms; 100 "
        f"episodes of 15 s would take {100 * 30 * tot / 1000 / 60:.1f} min).",
    ]
    body = "\n".join(lines)
    print(body)
    if not args.no_write:
        write_section("closed loop", body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
