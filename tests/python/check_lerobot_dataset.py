"""Check that a dataset written by `oflow sim collect` reads in the Python stack.

Usage: python check_lerobot_dataset.py DATASET_DIR REFERENCE_DIR

Reads every episode parquet with pyarrow, decodes every image with Pillow, checks the counts
against meta/info.json, meta/episodes.jsonl and meta/tasks.jsonl, and compares each column's
arrow type with the same column of REFERENCE_DIR (a LeRobot v2.1 dataset written by pyarrow
the way LeRobot writes it: tests/fixtures/lerobot/v2.1). Exits non-zero with a message naming
the file and column on the first mismatch.
"""

import io
import json
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image


def fail(msg: str) -> None:
    print(f"check_lerobot_dataset: {msg}", file=sys.stderr)
    sys.exit(1)


def kind(t: pa.DataType) -> str:
    """Arrow type up to sizes: what LeRobot's loader depends on."""
    if pa.types.is_fixed_size_list(t):
        return f"fixed_size_list<{t.value_type}>"
    if pa.types.is_list(t):
        return f"list<{t.value_type}>"
    if pa.types.is_struct(t):
        return "struct<" + ", ".join(f"{f.name}: {f.type}" for f in t) + ">"
    return str(t)


def main() -> None:
    root, reference = Path(sys.argv[1]), Path(sys.argv[2])
    info = json.loads((root / "meta/info.json").read_text())
    if info["codebase_version"] != "v2.1":
        fail(f"{root}/meta/info.json: codebase_version {info['codebase_version']}, expected v2.1")
    episodes = [json.loads(l) for l in (root / "meta/episodes.jsonl").read_text().splitlines() if l]
    tasks = [json.loads(l) for l in (root / "meta/tasks.jsonl").read_text().splitlines() if l]
    ref_file = sorted((reference / "data").rglob("*.parquet"))[0]
    ref_types = {f.name: kind(f.type) for f in pq.read_schema(ref_file)}

    if len(episodes) != info["total_episodes"] or len(tasks) != info["total_tasks"]:
        fail(f"{root}/meta: episode or task counts disagree with info.json")
    frames = 0
    for ep in episodes:
        e = ep["episode_index"]
        path = root / info["data_path"].format(episode_chunk=e // info["chunks_size"], episode_index=e)
        table = pq.read_table(path)
        for field in table.schema:
            want = ref_types.get(field.name)
            if want is not None and kind(field.type) != want:
                fail(f"{path}: column '{field.name}' is {kind(field.type)}, LeRobot writes {want}")
        for name, feature in info["features"].items():
            if name not in table.column_names:
                fail(f"{path}: column '{name}' declared in info.json is missing")
            if feature["dtype"] == "float32" and feature["shape"] != [1]:
                if table.schema.field(name).type.list_size != feature["shape"][0]:
                    fail(f"{path}: column '{name}' has the wrong vector size")
        if table.num_rows != ep["length"]:
            fail(f"{path}: {table.num_rows} rows, episodes.jsonl says {ep['length']}")
        if table.column("episode_index").to_pylist() != [e] * ep["length"]:
            fail(f"{path}: episode_index column is not {e}")
        shape = info["features"]["observation.images.top"]["shape"]
        for k, cell in enumerate(table.column("observation.images.top").to_pylist()):
            img = Image.open(io.BytesIO(cell["bytes"]))
            if list(img.size[::-1]) + [len(img.getbands())] != shape:
                fail(f"{path}: frame {k} image is {img.size} {img.mode}, expected {shape}")
        frames += table.num_rows
    if frames != info["total_frames"]:
        fail(f"{root}: {frames} frames, info.json says {info['total_frames']}")
    print(f"check_lerobot_dataset: {len(episodes)} episodes, {frames} frames read by pyarrow "
          f"{pa.__version__}; column types match the LeRobot reference")


if __name__ == "__main__":
    main()
