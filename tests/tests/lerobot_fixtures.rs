//! Datasets written by pyarrow the way LeRobot writes them (`fixtures/lerobot/make_fixtures.py`)
//! read back with the right counts and values, and corrupt copies fail with errors that name
//! the file, episode and column.

use std::path::PathBuf;

use oflow_data::{LeRobotDataset, Version};
use serde_json::Value;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/lerobot")
}

fn expected() -> Value {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

#[test]
fn python_written_v21_and_v30_read_back_with_counts_and_values() {
    let expected = expected();
    for (name, version) in [("v2.1", Version::V2_1), ("v3.0", Version::V3_0)] {
        let want = &expected["formats"][name];
        let dataset =
            LeRobotDataset::open(&fixtures().join(want["path"].as_str().unwrap())).unwrap();
        assert_eq!(dataset.version(), version);
        assert_eq!(
            dataset.num_episodes() as u64,
            want["total_episodes"].as_u64().unwrap()
        );
        assert_eq!(
            dataset.num_frames() as u64,
            want["total_frames"].as_u64().unwrap()
        );
        assert_eq!(dataset.fps() as u64, want["fps"].as_u64().unwrap());
        let tasks: Vec<&str> = want["tasks"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t.as_str().unwrap())
            .collect();
        assert_eq!(dataset.tasks(), tasks.as_slice(), "{name}");
        for (meta, ep) in dataset
            .episodes()
            .iter()
            .zip(want["episodes"].as_array().unwrap())
        {
            assert_eq!(meta.index as u64, ep["episode_index"].as_u64().unwrap());
            assert_eq!(meta.length as u64, ep["length"].as_u64().unwrap());
            assert_eq!(meta.tasks, vec![ep["task"].as_str().unwrap().to_string()]);
            let episode = dataset.read_episode(meta.index).unwrap();
            assert_eq!(episode.length, meta.length);
            let task = ep["task_index"].as_i64().unwrap();
            assert!(episode.task_index.iter().all(|&t| t == task), "{name}");
            // Every value follows the fixture's formulas.
            let e = meta.index as f32;
            for f in 0..episode.length {
                let state = episode.vector("observation.state").unwrap().row(f);
                let want_state: Vec<f32> = (0..4)
                    .map(|j| e * 100.0 + f as f32 + 0.25 * j as f32)
                    .collect();
                assert_eq!(state, want_state.as_slice(), "{name} e{e} f{f}");
                let action = episode.vector("action").unwrap().row(f);
                let want_action: Vec<f32> = (0..3)
                    .map(|j| -(e * 10.0 + f as f32) - 0.5 * j as f32 + 0.0)
                    .collect();
                assert_eq!(action, want_action.as_slice(), "{name} e{e} f{f}");
                assert_eq!(episode.timestamps[f], f as f32 / 10.0);
                let image = episode.image("observation.images.top", f).unwrap();
                assert_eq!((image.width, image.height), (16, 16));
                for (y, x, c) in [(0, 0, 0), (2, 5, 1), (15, 15, 2), (7, 3, 1)] {
                    let v = image.rgb[(y * 16 + x) * 3 + c];
                    let want = (meta.index * 50 + f * 10 + c * 3 + x + y) % 256;
                    assert_eq!(v as usize, want, "{name} e{e} f{f} ({y},{x},{c})");
                }
            }
        }
        for sample in expected["samples"].as_array().unwrap() {
            let episode = dataset
                .read_episode(sample["episode_index"].as_u64().unwrap() as usize)
                .unwrap();
            let f = sample["frame_index"].as_u64().unwrap() as usize;
            match sample["feature"].as_str().unwrap() {
                "timestamp" => assert_eq!(
                    episode.timestamps[f] as f64,
                    sample["value"].as_f64().unwrap()
                ),
                "observation.images.top" => {
                    let image = episode.image("observation.images.top", f).unwrap();
                    let (y, x, c) = (
                        sample["y"].as_u64().unwrap() as usize,
                        sample["x"].as_u64().unwrap() as usize,
                        sample["c"].as_u64().unwrap() as usize,
                    );
                    assert_eq!(
                        image.rgb[(y * 16 + x) * 3 + c] as u64,
                        sample["value"].as_u64().unwrap()
                    );
                }
                key => {
                    let want: Vec<f32> = sample["value"]
                        .as_array()
                        .unwrap()
                        .iter()
                        .map(|v| v.as_f64().unwrap() as f32)
                        .collect();
                    assert_eq!(
                        episode.vector(key).unwrap().row(f),
                        want.as_slice(),
                        "{name} {key}"
                    );
                }
            }
        }
        assert_eq!(dataset.validate_images().unwrap(), 16);
    }
}

#[test]
fn corrupt_fixtures_fail_naming_file_episode_and_column() {
    let root = fixtures().join("corrupt");
    let truncated = LeRobotDataset::open(&root.join("truncated-v2.1")).unwrap();
    assert!(truncated.read_episode(0).is_ok());
    let err = truncated.read_episode(1).unwrap_err().to_string();
    assert!(
        err.contains("episode_000001.parquet") && err.contains("episode 1"),
        "{err}"
    );

    let bad_png = LeRobotDataset::open(&root.join("bad-png-v2.1")).unwrap();
    let episode = bad_png.read_episode(0).unwrap();
    let err = episode
        .image("observation.images.top", 2)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("episode_000000.parquet")
            && err.contains("episode 0")
            && err.contains("'observation.images.top'")
            && err.contains("frame 2"),
        "{err}"
    );
    assert!(bad_png.validate_images().is_err());

    let err = LeRobotDataset::open(&root.join("missing-meta-v2.1"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("meta/info.json"), "{err}");
}

#[test]
fn declared_shapes_that_disagree_with_the_data_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("v2.1");
    // Copy the Python-written fixture, then declare a 7-d state in info.json.
    let src = fixtures().join("v2.1");
    for entry in [
        "meta/info.json",
        "meta/tasks.jsonl",
        "meta/episodes.jsonl",
        "data/chunk-000/episode_000000.parquet",
    ] {
        let to = root.join(entry);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(src.join(entry), &to).unwrap();
    }
    let info_path = root.join("meta/info.json");
    let mut info: Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"]["observation.state"]["shape"] = serde_json::json!([7]);
    std::fs::write(&info_path, serde_json::to_string(&info).unwrap()).unwrap();
    // Only episode 0's file was copied: total counts still come from the metadata.
    let dataset = LeRobotDataset::open(&root).unwrap();
    let err = dataset.read_episode(0).unwrap_err().to_string();
    assert!(
        err.contains("episode_000000.parquet")
            && err.contains("'observation.state'")
            && err.contains("7 values"),
        "{err}"
    );
    let err = dataset.read_episode(1).unwrap_err().to_string();
    assert!(err.contains("episode_000001.parquet"), "{err}");
}
