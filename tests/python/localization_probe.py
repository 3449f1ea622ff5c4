"""Can an attention head find the target in a latent cache, and tell where it is?

A diagnostic beside `oflow probe` (whose ridge regression reads positions off all tokens of a
frame, flattened). A cross-attention head reads tokens through one shared linear map, so this
measures what such a map can do, on held-out episodes:

- localization: one logistic classifier shared by every patch, per instruction, scores which
  patch holds the target (in `reach` the named marker, elsewhere the manipulated object); the
  score is right when its arg-max over the frame's patches is the target's patch;
- place: R^2 of one ridge regression from a single token to its own (row, column), i.e. whether
  the value an attention head reads says where the token is.

Episodes are split in order: the first 80 % train, the last 13 % test. Needs numpy,
scikit-learn, pyarrow, pillow and safetensors.

    python tests/python/localization_probe.py --dataset DATA --cache CACHE [--cache CACHE2 ...]
"""

import argparse
import glob
import json
import os

import numpy as np
import pyarrow.parquet as pq
from safetensors.numpy import load_file
from sklearn.linear_model import LogisticRegression, Ridge


def frames(dataset):
    """Environment state, episode and task index of every frame, in dataset order."""
    env, episode, task = [], [], []
    for line in open(os.path.join(dataset, "meta", "episodes.jsonl")):
        index = json.loads(line)["episode_index"]
        path = glob.glob(os.path.join(dataset, "data", "chunk-*", f"episode_{index:06d}.parquet"))[0]
        t = pq.read_table(path, columns=["observation.environment_state", "task_index"]).to_pydict()
        env += t["observation.environment_state"]
        task += t["task_index"]
        episode += [index] * len(t["task_index"])
    return np.array(env, np.float32), np.array(episode), np.array(task)


def latents(cache, episodes):
    out, seen = [], {}
    for e in dict.fromkeys(episodes):
        seen[e] = load_file(os.path.join(cache, "episodes", f"episode_{e:06d}.safetensors"))["latents"]
        out.append(seen[e].astype(np.float32))
    return np.concatenate(out)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--cache", action="append", required=True)
    args = ap.parse_args()
    names = json.load(open(os.path.join(args.dataset, "meta", "oflow_sim.json")))["environment_state_names"]
    tasks = [json.loads(l)["task"] for l in open(os.path.join(args.dataset, "meta", "tasks.jsonl"))]
    env, episode, task = frames(args.dataset)
    order = sorted(set(episode))
    rank = {e: i for i, e in enumerate(order)}
    position = np.array([rank[e] / len(order) for e in episode])
    train, test = position < 0.8, position >= 0.87
    for cache in args.cache:
        x = latents(cache, episode)
        n, tokens, width = x.shape
        side = int(round(tokens ** 0.5))
        print(f"{cache}: {n} frames of {side}x{side} tokens x {width}")
        # Place: one ridge map from a token to its own (row, column).
        grid = np.stack(np.meshgrid(np.arange(side), np.arange(side), indexing="ij"), -1).reshape(tokens, 2) / (side - 1)
        fit = Ridge(alpha=1.0).fit(x[train].reshape(-1, width), np.tile(grid, (train.sum(), 1)))
        pred, truth = fit.predict(x[test].reshape(-1, width)), np.tile(grid, (test.sum(), 1))
        r2 = 1 - ((pred - truth) ** 2).sum(0) / ((truth - truth.mean(0)) ** 2).sum(0)
        print(f"  place of a token from its own features: R^2 row {r2[0]:.3f}, column {r2[1]:.3f}")
        # Localization: per instruction, a classifier shared by every patch.
        for t, text in enumerate(tasks):
            rows = task == t
            if rows.sum() == 0:
                continue
            key = "goal" if text.startswith("reach") else "object"
            xy = env[:, [names.index(f"{key}_x"), names.index(f"{key}_y")]]
            col = np.clip((xy[:, 0] * side).astype(int), 0, side - 1)
            row = np.clip(((1 - xy[:, 1]) * side).astype(int), 0, side - 1)
            target = row * side + col
            tr, te = train & rows, test & rows
            if tr.sum() == 0 or te.sum() == 0:
                continue
            labels = np.zeros((tr.sum(), tokens))
            labels[np.arange(tr.sum()), target[tr]] = 1
            clf = LogisticRegression(max_iter=300, C=10).fit(x[tr].reshape(-1, width), labels.reshape(-1))
            score = clf.decision_function(x[te].reshape(-1, width)).reshape(te.sum(), tokens)
            hit = (score.argmax(1) == target[te]).mean()
            print(f"  '{text}': the {key}'s patch found in {100 * hit:.0f} % of {te.sum()} test frames")


if __name__ == "__main__":
    main()
