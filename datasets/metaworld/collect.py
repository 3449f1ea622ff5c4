"""Record MetaWorld demonstrations with MetaWorld's own scripted policies as a LeRobot v2.1
dataset (PNG frames in parquet). See datasets/metaworld/README.md.

    MUJOCO_GL=osmesa python datasets/metaworld/collect.py --out runs/metaworld/data \
        --tasks all --episodes 20 --seed 0 --size 112 --action-repeat 2

Resumable: every finished episode is on disk with a progress record, and a rerun with the same
settings continues after the last one; meta/info.json is written last and marks a finished
dataset. A rerun with other settings is refused (pass --overwrite to start over).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import mw_common as mw  # noqa: E402
from lerobot_v21 import Writer, features  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--tasks", default="all", help="comma-separated MetaWorld task names, or all")
    p.add_argument("--episodes", type=int, default=20, help="successful demonstrations per task")
    p.add_argument("--seed", type=int, default=0, help="episode seeds: seed + 10000 * (position of the task in the benchmark list) + attempt")
    p.add_argument("--size", type=int, default=112, help="square image side in pixels")
    p.add_argument("--camera", default="corner")
    p.add_argument("--action-repeat", type=int, default=2, help="simulator steps per recorded frame")
    p.add_argument("--max-steps", type=int, default=500, help="simulator steps before an expert run counts as failed")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args()

    tasks = list(mw.TASKS) if args.tasks == "all" else args.tasks.split(",")
    for t in tasks:
        if t not in mw.TASKS:
            raise SystemExit(f"--tasks: unknown task '{t}' (expected one of {', '.join(mw.TASKS)} or all)")
    settings = {
        "generator": "datasets/metaworld/collect.py v1",
        "tasks": tasks,
        "episodes": args.episodes,
        "seed": args.seed,
        "size": args.size,
        "camera": args.camera,
        "action_repeat": args.action_repeat,
        "max_steps": args.max_steps,
    }
    out: Path = args.out
    progress = out / ".progress"
    if out.exists() and args.overwrite:
        shutil.rmtree(out)
    if (out / "meta/info.json").exists():
        old = json.loads((out / "meta/oflow_metaworld.json").read_text())["settings"]
        if old != settings:
            diff = [k for k in settings if old.get(k) != settings[k]]
            raise SystemExit(f"{out}: a finished dataset with other settings ({', '.join(diff)}); pass --overwrite")
        print(f"{out}: already complete", file=sys.stderr)
        return
    progress.mkdir(parents=True, exist_ok=True)
    settings_file = progress / "settings.json"
    if settings_file.exists():
        old = json.loads(settings_file.read_text())
        if old != settings:
            diff = [k for k in settings if old.get(k) != settings[k]]
            raise SystemExit(
                f"{out}: an unfinished collection with other settings ({', '.join(diff)}); "
                "rerun with the same settings to continue, or pass --overwrite"
            )
    else:
        settings_file.write_text(json.dumps(settings, indent=2))

    import gymnasium  # noqa: F401  (fail early with the import error)

    dt = None
    feats = features(
        {f"observation.images.{args.camera}": [args.size, args.size, 3]},
        {"observation.state": (4, mw.STATE_NAMES), "action": (4, mw.ACTION_NAMES)},
    )
    records = sorted(progress.glob("episode_*.json"))
    done = [json.loads(r.read_text()) for r in records]
    e = len(done)
    index = sum(d["length"] for d in done)
    started = time.time()
    for ti, task in enumerate(tasks):
        # Seeds follow the task's position in the benchmark list, not in --tasks.
        base_seed = args.seed + 10000 * list(mw.TASKS).index(task)
        have = [d for d in done if d["task"] == task]
        if len(have) >= args.episodes:
            continue
        env = mw.make_env(task, base_seed, args.size, args.camera)
        dt = env.unwrapped.dt
        writer = Writer(out, fps=round(1.0 / (dt * args.action_repeat)), robot_type="sawyer", feats=feats)
        policy = mw.expert(task)
        attempt = max([d["attempt"] for d in have], default=-1) + 1
        skipped = []
        while len(have) < args.episodes:
            seed = base_seed + attempt
            obs, _ = env.reset(seed=seed)
            frames = {f"observation.images.{args.camera}": [], "observation.state": [], "action": []}
            success = False
            for _ in range(args.max_steps // args.action_repeat):
                action = policy.get_action(obs).astype("float32")
                frames[f"observation.images.{args.camera}"].append(mw.image(env, args.camera))
                frames["observation.state"].append(mw.state(obs))
                frames["action"].append(action.clip(-1, 1))
                obs, success, done_flag = mw.step(env, action, args.action_repeat)
                if success or done_flag:
                    break
            if not success:
                skipped.append(seed)
                attempt += 1
                continue
            stats = writer.write_episode(e, index, ti, frames)
            record = {
                "episode_index": e,
                "task": task,
                "task_index": ti,
                "seed": seed,
                "attempt": attempt,
                "length": len(frames["action"]),
                "skipped_seeds": skipped,
                "stats": stats,
            }
            tmp = progress / f"episode_{e:06d}.json.tmp"
            tmp.write_text(json.dumps(record))
            tmp.replace(progress / f"episode_{e:06d}.json")
            done.append(record)
            have.append(record)
            print(
                f"{task}: episode {len(have)}/{args.episodes} ({record['length']} frames, seed {seed}) "
                f"[{time.time() - started:.0f} s]",
                file=sys.stderr,
            )
            index += record["length"]
            e += 1
            attempt += 1
            skipped = []
        env.close()

    if dt is None:
        env = mw.make_env(tasks[0], args.seed, args.size, args.camera)
        dt = env.unwrapped.dt
        env.close()
    writer = Writer(out, fps=round(1.0 / (dt * args.action_repeat)), robot_type="sawyer", feats=feats)
    done.sort(key=lambda d: d["episode_index"])
    (out / "meta").mkdir(parents=True, exist_ok=True)
    provenance = {
        "settings": settings,
        "episodes": [{k: d[k] for k in ("episode_index", "task", "seed", "length", "skipped_seeds")} for d in done],
    }
    (out / "meta/oflow_metaworld.json").write_text(json.dumps(provenance, indent=2))
    writer.finish(
        [mw.TASKS[t] for t in tasks],
        [{"episode_index": d["episode_index"], "tasks": [mw.TASKS[d["task"]]], "length": d["length"]} for d in done],
        [{"episode_index": d["episode_index"], "stats": d["stats"]} for d in done],
    )
    shutil.rmtree(progress)
    print(f"{out}: {len(done)} episodes, {index} frames", file=sys.stderr)


if __name__ == "__main__":
    main()
