"""Closed-loop evaluation on the sim task: N seeded rollouts per condition, through the
real server and executor, judged, and scored by `tacsushi-eval`.

    python -m tacsushi_train.closed_loop --out out/loop/eval --rollouts 50 --jobs 2 \\
        --scripted --policy random=models/generated/tiny --policy M6=out/loop/packages/m6

Per condition and split (in distribution, held out), rollout `i` uses the task seed of the
scripted demonstrator's episode `i` of `--seed` (`--seed + i` without `--scripted`), so
every condition meets the same balls:

* `--policy NAME=PKG`: `tacsushi-server` on the package (loopback, a port the OS picks),
  and `tacsushi-executor run --hand sim --mode async --task-seed N [--held-out]` against
  it (K = the package's `default_exec_steps`, 12), `--jobs` robots at a time;
* `--scripted`: the scripted demonstrator (`tacsushi-executor collect`, no failures
  planned) on the same seeds.

Each rollout's judge verdict (quality 1-5, success iff >= 3) becomes one row of
`OUT/ratings.jsonl`, its quality given as every rater's rating (the judge stands in for
the paper's five people and three VLMs; it is not one of them). `tacsushi-eval` then
prints per-condition success rates with Wilson 95 % intervals and draws `OUT/eval.png`.
The motion metrics of every rollout (boundary jump, velocity cosine across the boundary,
intra-chunk acceleration) are summarised per condition in `OUT/summary.json` and the
table, with how many rollouts failed each judge criterion (`failed_criteria`). Exit 0 when every rollout ran and was judged, 1 otherwise.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .server import REPO, Server

SPLITS = (("ID", False), ("OOD", True))
# tacsushi-eval keeps one split per task, as the paper's held-out ingredients are tasks of
# their own: the held-out balls are the task "held-out rice ball".
TASK = {"ID": "rice ball", "OOD": "held-out rice ball"}


def log(msg: str) -> None:
    print(f"[closed-loop] {msg}", file=sys.stderr, flush=True)


def rollout(bin_dir: Path, url: str, seed: int, held_out: bool, duration: str, record: Path | None) -> dict:
    cmd = [str(bin_dir / "tacsushi-executor"), "run", "--server", url, "--hand", "sim", "--mode", "async",
           "--task-seed", str(seed), "--duration", duration, "--json"]
    if held_out:
        cmd.append("--held-out")
    if record is not None:
        cmd += ["--record", str(record)]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    try:
        summary = json.loads(p.stdout)
    except json.JSONDecodeError:
        raise RuntimeError(f"seed {seed}: tacsushi-executor run exited {p.returncode} without a summary:\n{p.stderr[-2000:]}")
    return summary


def scripted(bin_dir: Path, out: Path, seed: int, n: int, held_out: bool, jobs: int) -> list[dict]:
    # A fresh set: resuming an earlier one would report its episodes as skipped, unjudged.
    shutil.rmtree(out, ignore_errors=True)
    cmd = [str(bin_dir / "tacsushi-executor"), "collect", "--out", str(out), "--episodes", str(n), "--seed", str(seed),
           "--failure-share", "0", "--jobs", str(jobs), "--json"]
    if held_out:
        cmd.append("--held-out")
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    if p.returncode != 0:
        raise RuntimeError(f"tacsushi-executor collect exited {p.returncode}:\n{p.stderr[-2000:]}")
    return json.loads(p.stdout)["episode_list"]


def judgement(summary: dict) -> dict:
    task = summary.get("task") or {}
    j = task.get("judgement")
    if not j:
        raise RuntimeError(f"a rollout summary without task.judgement: {json.dumps(summary)[:300]}")
    return j


def motion(summaries: list[dict]) -> dict:
    """Medians over rollouts of each rollout's p50 transition metrics."""
    out = {}
    for key in ("boundary_jump_rad", "boundary_velocity_cosine", "intra_chunk_accel_rad"):
        vals = [s["transitions"][key]["p50"] for s in summaries if s.get("transitions", {}).get(key, {}).get("p50") is not None]
        out[key] = float(np.median(vals)) if vals else None
    return out


def failed_criteria(summaries: list[dict]) -> dict[str, int]:
    """Per judge criterion, the rollouts it failed (its grade below 3, the success bound)."""
    out: dict[str, int] = {}
    for s in summaries:
        for name, grade in (s.get("task") or {}).get("judgement", {}).get("grades", []):
            if grade < 3:
                out[name] = out.get(name, 0) + 1
    return dict(sorted(out.items()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tacsushi_train.closed_loop", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--policy", action="append", default=[], metavar="NAME=PKG", help="a condition served from a package (repeatable)")
    p.add_argument("--scripted", action="store_true", help="also score the scripted demonstrator (first; its seeds are everyone's)")
    p.add_argument("--rollouts", type=int, default=50, help="rollouts per condition and split (default 50)")
    p.add_argument("--seed", type=int, default=100_000, help="task seed of rollout 0 (default 100000, apart from the demonstrations')")
    p.add_argument("--splits", default="ID,OOD", help="ID, OOD or both (default ID,OOD)")
    p.add_argument("--duration", default="3s", help="rollout length (default 3s, as the demonstrations)")
    p.add_argument("--jobs", type=int, default=2, help="robots at a time against one server (default 2)")
    p.add_argument("--bin", type=Path, default=REPO / "target/release", help="directory with tacsushi-{server,executor,eval}")
    p.add_argument("--keep-episodes", action="store_true", help="record every rollout under OUT/episodes/")
    args = p.parse_args(argv)
    if args.rollouts < 1 or args.jobs < 1:
        p.error("--rollouts and --jobs must be at least 1")
    splits = [(s, h) for s, h in SPLITS if s in args.splits.split(",")]
    if not splits:
        p.error("--splits: give ID, OOD or ID,OOD")
    policies = []
    for spec in args.policy:
        name, _, pkg = spec.partition("=")
        if not name or not pkg or not (Path(pkg) / "manifest.toml").is_file():
            p.error(f"--policy {spec}: give NAME=PKG with PKG a model package directory")
        policies.append((name, Path(pkg)))
    args.out.mkdir(parents=True, exist_ok=True)
    rows, per_condition, failures = [], {}, 0
    t_all = time.monotonic()

    def add(name: str, split: str, i: int, summary_or_episode: dict, judged: dict):
        q = int(judged["quality"])
        rows.append({"rollout_id": f"{name}/{split}/{i}", "method": name, "task": TASK[split], "split": split,
                     "human": [q] * 5, "vlm": [q] * 3})
        per_condition.setdefault(name, {}).setdefault(split, []).append({"quality": q, "success": bool(judged["success"]),
                                                                          "summary": summary_or_episode})

    # The scripted demonstrator runs first: its episodes' task seeds are every condition's.
    seeds = {split: [args.seed + i for i in range(args.rollouts)] for split, _ in splits}
    if args.scripted:
        for split, held in splits:
            t0 = time.monotonic()
            eps = scripted(args.bin, args.out / "episodes" / "scripted" / split, args.seed, args.rollouts, held, args.jobs)
            seeds[split] = [int(ep["seed"]) for ep in eps]
            for i, ep in enumerate(eps):
                add("scripted", split, i, ep, {"quality": ep["quality"], "success": ep["outcome"] == "success"})
            ok = sum(r["success"] for r in per_condition["scripted"][split])
            log(f"scripted {split}: {ok}/{len(eps)} successful ({time.monotonic() - t0:.0f} s)")
    for name, pkg in policies:
        server = Server(args.bin / "tacsushi-server", pkg, ())
        log(f"{name}: serving {pkg} at {server.addr}")
        for split, held in splits:
            t0 = time.monotonic()
            rec = args.out / "episodes" / name / split if args.keep_episodes else None
            if rec:
                rec.mkdir(parents=True, exist_ok=True)
            with cf.ThreadPoolExecutor(args.jobs) as pool:
                futs = {pool.submit(rollout, args.bin, server.url, seeds[split][i], held, args.duration,
                                    rec / f"rollout_{i:04}.mcap" if rec else None): i for i in range(args.rollouts)}
                done = 0
                for fut in cf.as_completed(futs):
                    i = futs[fut]
                    try:
                        s = fut.result()
                        add(name, split, i, s, judgement(s))
                    except RuntimeError as e:
                        failures += 1
                        log(f"{name} {split} rollout {i}: {e}")
                    done += 1
                    if done % 10 == 0 or done == args.rollouts:
                        log(f"{name} {split}: {done}/{args.rollouts} rollouts")
            res = per_condition.get(name, {}).get(split, [])
            log(f"{name} {split}: {sum(r['success'] for r in res)}/{len(res)} successful ({time.monotonic() - t0:.0f} s)")
        server.stop()

    rows.sort(key=lambda r: r["rollout_id"])
    ratings = args.out / "ratings.jsonl"
    ratings.write_text("".join(json.dumps(r) + "\n" for r in rows))
    ev = subprocess.run([str(args.bin / "tacsushi-eval"), str(ratings), "--plot", str(args.out / "eval")], capture_output=True, text=True)
    print(ev.stdout, end="")
    if ev.returncode != 0:
        log(f"tacsushi-eval exited {ev.returncode}: {ev.stderr}")
        return 1
    summary = {"rollouts_per_cell": args.rollouts, "seed": args.seed, "seconds": round(time.monotonic() - t_all, 1), "conditions": {}}
    lines = ["", "condition   split     k/n   rate    quality p50  boundary jump p50  velocity cos p50  accel p50"]
    lines[-1] += "\n" + " " * 43 + "(rad)               (cos)  (rad/step^2)"
    for name, splits_res in per_condition.items():
        summary["conditions"][name] = {}
        for split, res in splits_res.items():
            k, n = sum(r["success"] for r in res), len(res)
            m = motion([r["summary"] for r in res]) if name != "scripted" else {}
            if name != "scripted":
                m["failed_criteria"] = failed_criteria([r["summary"] for r in res])
            summary["conditions"][name][split] = {"successes": k, "n": n, "quality_median": float(np.median([r["quality"] for r in res])), **m}
            fmt = lambda v, f: format("-", f">{f.split('.')[0]}s") if v is None else format(v, f)  # noqa: E731
            lines.append(f"{name:<11} {split:<5} {k:>3}/{n:<3} {100 * k / n:5.1f} %  {np.median([r['quality'] for r in res]):>7.1f}"
                         f"  {fmt(m.get('boundary_jump_rad'), '17.4f')}  {fmt(m.get('boundary_velocity_cosine'), '16.3f')}"
                         f"  {fmt(m.get('intra_chunk_accel_rad'), '9.5f')}")
    print("\n".join(lines))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    log(f"wrote {ratings}, {args.out / 'eval.png'} and {args.out / 'summary.json'} in {time.monotonic() - t_all:.0f} s")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
