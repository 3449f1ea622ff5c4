"""Closed-loop MetaWorld evaluation of a served policy through openpi-client (or of
MetaWorld's scripted expert with --expert), with MetaWorld's own success flag.

    oflow serve --policy runs/metaworld/variants/oflow/policy.safetensors --port 8000 &
    MUJOCO_GL=osmesa python datasets/metaworld/eval.py --port 8000 --tasks all --episodes 10 \
        --out runs/metaworld/eval/oflow.json

Each query sends {"observation/image": uint8 [S, S, 3] (the upright corner camera),
"observation/state": float32 [4] (hand xyz, gripper opening), "prompt": instruction}; the
first --exec-horizon actions of the returned chunk are executed, each for --action-repeat
simulator steps (the collector's frame stride), before the next query. An episode succeeds
when MetaWorld's info["success"] is set within --max-steps simulator steps.

Resumable: every finished episode is appended to OUT.episodes.jsonl, and a rerun skips the
episodes already there (the settings must match).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mw_common as mw  # noqa: E402


def run_episode(env, task, seed, args, client):
    obs, _ = env.reset(seed=seed)
    policy = mw.expert(task) if client is None else None
    queue: list[np.ndarray] = []
    steps = 0
    queries = []
    while steps < args.max_steps:
        if policy is not None:
            action = policy.get_action(obs)
        else:
            if not queue:
                request = {
                    "observation/image": mw.image(env, args.camera),
                    "observation/state": mw.state(obs),
                    "prompt": mw.TASKS[task],
                }
                t = time.perf_counter()
                chunk = np.asarray(client.infer(request)["actions"], dtype=np.float32)
                queries.append((time.perf_counter() - t) * 1e3)
                if chunk.ndim != 2 or chunk.shape[1] != 4:
                    raise SystemExit(f"the server returned actions of shape {chunk.shape}, expected [H, 4]")
                queue = list(chunk[: args.exec_horizon])
            action = queue.pop(0)
        obs, success, done = mw.step(env, action, args.action_repeat)
        steps += args.action_repeat
        if success:
            return True, steps, queries
        if done:
            break
    return False, steps, queries


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key", default=None)
    p.add_argument("--expert", action="store_true", help="run MetaWorld's scripted policy instead of a server")
    p.add_argument("--tasks", default="all")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task")
    p.add_argument("--seed", type=int, default=1000, help="episode k of task i uses seed + 10000 * i + k (demos use 0..)")
    p.add_argument("--exec-horizon", type=int, default=8, help="actions executed per query")
    p.add_argument("--action-repeat", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=500, help="simulator steps (MetaWorld's max_path_length)")
    p.add_argument("--size", type=int, default=112)
    p.add_argument("--camera", default="corner")
    p.add_argument("--out", type=Path, required=True, help="summary JSON (episodes go to OUT.episodes.jsonl)")
    args = p.parse_args()

    tasks = list(mw.TASKS) if args.tasks == "all" else args.tasks.split(",")
    for t in tasks:
        if t not in mw.TASKS:
            raise SystemExit(f"--tasks: unknown task '{t}' (expected one of {', '.join(mw.TASKS)} or all)")
    client, metadata = None, {"policy": {"variant": "scripted expert"}}
    if not args.expert:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        client = WebsocketClientPolicy(args.host, args.port, api_key=args.api_key)
        metadata = client.get_server_metadata()
        h = metadata.get("action_horizon", 0)
        if args.exec_horizon > h:
            raise SystemExit(f"--exec-horizon {args.exec_horizon} exceeds the server's action_horizon {h}")

    settings = {k: getattr(args, k) for k in ("expert", "seed", "exec_horizon", "action_repeat", "max_steps", "size", "camera")}
    log = args.out.with_suffix(".episodes.jsonl")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    done = {}
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            if r["settings"] != settings:
                raise SystemExit(f"{log}: episodes recorded with other settings; delete it to start over")
            done[(r["task"], r["episode"])] = r
    started = time.time()
    with open(log, "a") as f:
        for task in tasks:
            todo = [k for k in range(args.episodes) if (task, k) not in done]
            if not todo:
                continue
            env = mw.make_env(task, args.seed + 10000 * mw_task_index(task), args.size, args.camera)
            for k in todo:
                seed = args.seed + 10000 * mw_task_index(task) + k
                success, steps, queries = run_episode(env, task, seed, args, client)
                r = {"task": task, "episode": k, "seed": seed, "success": success, "steps": steps, "query_ms": queries, "settings": settings}
                f.write(json.dumps(r) + "\n")
                f.flush()
                done[(task, k)] = r
                print(f"{task} episode {k}: {'success' if success else 'failure'} after {steps} steps [{time.time() - started:.0f} s]", file=sys.stderr)
            env.close()

    summary = {"policy": metadata.get("policy", {}), "settings": settings, "tasks": {}}
    total_s, total_n, lat = 0, 0, []
    for task in tasks:
        rs = [done[(task, k)] for k in range(args.episodes)]
        s = sum(r["success"] for r in rs)
        total_s += s
        total_n += len(rs)
        lat += [q for r in rs for q in r["query_ms"]]
        summary["tasks"][task] = {
            "success": s / len(rs),
            "ci95": mw.wilson(s, len(rs)),
            "episodes": len(rs),
            "successes": s,
            "mean_steps": float(np.mean([r["steps"] for r in rs])),
        }
    summary["success"] = total_s / total_n
    summary["ci95"] = mw.wilson(total_s, total_n)
    summary["episodes"] = total_n
    if lat:
        summary["query_ms"] = {"mean": float(np.mean(lat)), "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "queries": len(lat)}
    args.out.write_text(json.dumps(summary, indent=2))
    print(json.dumps({t: v["success"] for t, v in summary["tasks"].items()} | {"mean": summary["success"]}), file=sys.stderr)


def mw_task_index(task: str) -> int:
    """A task's position in the benchmark list (seeds do not depend on --tasks)."""
    return list(mw.TASKS).index(task)


if __name__ == "__main__":
    main()
