"""A minimal LeRobot v2.1 writer (images embedded as PNG in parquet, no videos).

It writes what lerobot 0.3.x's `LeRobotDataset` writes for an image-only dataset, the layout
`oflow dataset inspect` and the training stages read (see datasets/README.md and
tests/fixtures/lerobot/FORMAT_NOTES.md): meta/info.json, tasks.jsonl, episodes.jsonl,
episodes_stats.jsonl and one parquet file per episode. Used by the MetaWorld collector;
standalone (numpy, pyarrow, Pillow).

Episodes are written one at a time into the target folder; `finish()` writes meta/ last, so a
folder without meta/info.json is an unfinished collection that a rerun can continue.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
IMAGE_NAME = "frame_{frame_index:06d}.png"
CHUNKS_SIZE = 1000
IMAGE_TYPE = pa.struct({"bytes": pa.binary(), "path": pa.string()})
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def png_bytes(rgb: np.ndarray) -> bytes:
    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="PNG")
    return out.getvalue()


def _feature_json(ft: dict) -> dict:
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    if ft["shape"] == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "Sequence"}


def _arrow_type(ft: dict) -> pa.DataType:
    if ft["dtype"] == "image":
        return IMAGE_TYPE
    value = {"float32": pa.float32(), "int64": pa.int64()}[ft["dtype"]]
    return value if ft["shape"] == [1] else pa.list_(value, ft["shape"][0])


def features(images: dict[str, list[int]], vectors: dict[str, tuple[int, list[str] | None]]) -> dict:
    """LeRobot feature dict: `images` maps key -> [H, W, 3], `vectors` key -> (length, names)."""
    out = {}
    for key, shape in images.items():
        out[key] = {"dtype": "image", "shape": list(shape), "names": ["height", "width", "channel"]}
    for key, (n, names) in vectors.items():
        out[key] = {"dtype": "float32", "shape": [n], "names": names}
    out["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in BOOKKEEPING[1:]:
        out[key] = {"dtype": "int64", "shape": [1], "names": None}
    return out


def _stats(key: str, ft: dict, values: list) -> dict:
    """lerobot's compute_episode_stats: images per channel in [0, 1] with shape [3, 1, 1]."""
    if ft["dtype"] == "image":
        arr = np.stack(values).astype(np.float64) / 255.0  # [T, H, W, 3]
        axis = (0, 1, 2)
        reshape = lambda v: v.reshape(3, 1, 1).tolist()  # noqa: E731
    else:
        arr = np.asarray(values, dtype=np.float64)
        if arr.ndim == 1:
            arr = arr[:, None]
        axis = 0
        reshape = lambda v: v.tolist()  # noqa: E731
    return {
        "min": reshape(arr.min(axis=axis)),
        "max": reshape(arr.max(axis=axis)),
        "mean": reshape(arr.mean(axis=axis)),
        "std": reshape(arr.std(axis=axis)),
        "count": [int(arr.shape[0])],
    }


class Writer:
    """Write episodes into `root` (created if missing)."""

    def __init__(self, root: Path, fps: int, robot_type: str, feats: dict):
        self.root = Path(root)
        self.fps = fps
        self.robot_type = robot_type
        self.features = feats
        self.schema = pa.schema([pa.field(k, _arrow_type(ft)) for k, ft in feats.items()]).with_metadata(
            {"huggingface": json.dumps({"info": {"features": {k: _feature_json(ft) for k, ft in feats.items()}}})}
        )

    def episode_path(self, e: int) -> Path:
        return self.root / DATA_PATH.format(episode_chunk=e // CHUNKS_SIZE, episode_index=e)

    def write_episode(self, e: int, first_index: int, task_index: int, frames: dict[str, list]) -> dict:
        """`frames` maps every non-bookkeeping feature to one value per frame (images uint8
        [H, W, 3]). Writes the parquet file atomically; returns the episode's stats."""
        n = len(next(iter(frames.values())))
        columns = {}
        for key, ft in self.features.items():
            if key in BOOKKEEPING:
                continue
            if ft["dtype"] == "image":
                columns[key] = [
                    {"bytes": png_bytes(img), "path": IMAGE_NAME.format(frame_index=f)} for f, img in enumerate(frames[key])
                ]
            else:
                columns[key] = [np.asarray(v, dtype=np.float32).tolist() for v in frames[key]]
        columns["timestamp"] = [f / self.fps for f in range(n)]
        columns["frame_index"] = list(range(n))
        columns["episode_index"] = [e] * n
        columns["index"] = list(range(first_index, first_index + n))
        columns["task_index"] = [task_index] * n
        table = pa.Table.from_arrays([pa.array(columns[f.name], type=f.type) for f in self.schema], schema=self.schema)
        path = self.episode_path(e)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".parquet.tmp")
        writer = pq.ParquetWriter(tmp, schema=table.schema)
        for offset in range(0, table.num_rows, 100):
            writer.write_table(table.slice(offset, 100))
        writer.close()
        tmp.replace(path)
        stats = {}
        for key, ft in self.features.items():
            values = frames[key] if key in frames else columns[key]
            stats[key] = _stats(key, ft, values)
        return stats

    def finish(self, tasks: list[str], episodes: list[dict], episodes_stats: list[dict]) -> None:
        """`episodes`: [{"episode_index", "tasks": [text], "length"}] in index order."""
        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        total = len(episodes)

        def jsonl(rows, name):
            with open(meta / name, "w", encoding="utf-8") as f:
                for row in rows:
                    f.write(json.dumps(row, ensure_ascii=False) + "\n")

        jsonl([{"task_index": i, "task": t} for i, t in enumerate(tasks)], "tasks.jsonl")
        jsonl(episodes, "episodes.jsonl")
        jsonl(episodes_stats, "episodes_stats.jsonl")
        info = {
            "codebase_version": "v2.1",
            "robot_type": self.robot_type,
            "total_episodes": total,
            "total_frames": sum(e["length"] for e in episodes),
            "total_tasks": len(tasks),
            "total_videos": 0,
            "total_chunks": (total - 1) // CHUNKS_SIZE + 1 if total else 0,
            "chunks_size": CHUNKS_SIZE,
            "fps": self.fps,
            "splits": {"train": f"0:{total}"},
            "data_path": DATA_PATH,
            "video_path": None,
            "features": self.features,
        }
        # info.json last: its presence marks a finished dataset.
        tmp = meta / "info.json.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(info, f, indent=4, ensure_ascii=False)
        tmp.replace(meta / "info.json")
