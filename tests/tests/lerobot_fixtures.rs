//! Datasets written by pyarrow the way LeRobot writes them (`fixtures/lerobot/make_fixtures.py`)
//! read back with the right counts and values, and corrupt copies fail with errors that name
//! the file, episode and column.

use std::path::{Path, PathBuf};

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

/// Copy `entries` of the Python-written v2.1 fixture into `root`.
fn copy_v21(root: &Path, entries: &[&str]) {
    let src = fixtures().join("v2.1");
    for entry in entries {
        let to = root.join(entry);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(src.join(entry), &to).unwrap();
    }
}

#[test]
fn declared_shapes_that_disagree_with_the_data_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("v2.1");
    // Copy the Python-written fixture, then declare a 7-d state in info.json.
    copy_v21(
        &root,
        &[
            "meta/info.json",
            "meta/tasks.jsonl",
            "meta/episodes.jsonl",
            "data/chunk-000/episode_000000.parquet",
        ],
    );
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

/// The fuzz case in which a 5 KB episode file's page header claims about 2 GB uncompressed
/// (`fixtures/fuzz/lerobot/parquet-page-size-2gb`: one byte naming the file, then its bytes) is
/// refused, naming the column and the page, before the parquet crate reserves that much (the
/// mutation broke another column's page header too, which the check meets first); the fuzz
/// harness's allocator checks that nothing large is reserved.
#[test]
fn a_page_header_claiming_2_gb_is_refused_before_it_is_reserved() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("v2.1");
    copy_v21(
        &root,
        &["meta/info.json", "meta/tasks.jsonl", "meta/episodes.jsonl"],
    );
    let case = std::fs::read(
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("fixtures/fuzz/lerobot/parquet-page-size-2gb"),
    )
    .unwrap();
    assert_eq!(case[0], 4, "the case names episode_000000.parquet");
    let file = root.join("data/chunk-000/episode_000000.parquet");
    std::fs::create_dir_all(file.parent().unwrap()).unwrap();
    std::fs::write(&file, &case[1..]).unwrap();
    let dataset = LeRobotDataset::open(&root).unwrap();
    let err = dataset.read_episode(0).unwrap_err().to_string();
    assert!(
        err.contains("episode_000000.parquet")
            && err.contains("episode 0")
            && err.contains("of row group 0: the page")
            && err.contains("the file is corrupt"),
        "{err}"
    );
}

/// The video variants (`fixtures/lerobot/make_video_fixtures.py`): AV1 in MP4 as LeRobot
/// writes it, against PyAV's decode of the same files.
mod video {
    use std::path::{Path, PathBuf};

    use oflow_data::video::VideoReader;
    use oflow_data::{DataError, LeRobotDataset};
    use serde_json::Value;

    use super::fixtures;

    fn expected() -> Value {
        let text = std::fs::read_to_string(fixtures().join("video-expected.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    }

    fn files(want: &Value) -> Vec<&Value> {
        want["files"].as_array().unwrap().iter().collect()
    }

    /// Width, height and the byte sizes of one frame's planes and RGB (of the file, or of
    /// the summary's common size).
    fn sizes(want: &Value) -> (usize, usize, usize, usize) {
        let (w, h) = (
            want["width"].as_u64().unwrap() as usize,
            want["height"].as_u64().unwrap() as usize,
        );
        (w, h, w * h + 2 * (w / 2) * (h / 2), w * h * 3)
    }

    /// Every AV1 file of the fixtures, the one oflow wrote (`video-oflow`) included.
    #[test]
    fn av1_planes_are_bit_exact_with_ffmpeg_and_rgb_within_3() {
        let want = expected();
        let mut worst = 0u8;
        assert!(files(&want).iter().any(|f| f["dataset"] == "video-oflow"));
        for file in files(&want) {
            let (w, h, yuv_size, rgb_size) = sizes(file);
            let root = fixtures().join(file["dataset"].as_str().unwrap());
            let path = root.join(file["video"].as_str().unwrap());
            let yuv = std::fs::read(fixtures().join(file["yuv"].as_str().unwrap())).unwrap();
            let rgb = std::fs::read(fixtures().join(file["rgb"].as_str().unwrap())).unwrap();
            let mut reader = VideoReader::open(&path).unwrap();
            let n = file["frames"].as_u64().unwrap() as usize;
            assert_eq!(reader.frame_count(), n, "{}", path.display());
            assert_eq!((reader.width() as usize, reader.height() as usize), (w, h));
            assert!(reader.codec().contains("AV1"), "{}", reader.codec());
            let times: Vec<f64> = file["timestamps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t.as_f64().unwrap())
                .collect();
            for (got, want) in reader.timestamps().iter().zip(&times) {
                assert!(
                    (got - want).abs() < 1e-9,
                    "{}: {got} vs {want}",
                    path.display()
                );
            }
            for f in 0..n {
                let frame = reader.frame_yuv(f).unwrap();
                let planes = [frame.y.as_slice(), &frame.u, &frame.v].concat();
                assert!(
                    planes == yuv[f * yuv_size..(f + 1) * yuv_size],
                    "{} frame {f}: YUV planes differ from FFmpeg's",
                    path.display()
                );
                let image = frame.to_rgb();
                for (a, b) in image.rgb.iter().zip(&rgb[f * rgb_size..(f + 1) * rgb_size]) {
                    worst = worst.max(a.abs_diff(*b));
                }
            }
        }
        assert!(worst <= 3, "RGB differs from PyAV's rgb24 by up to {worst}");
    }

    #[test]
    fn frames_asked_for_out_of_order_are_the_frames_decoded_in_order() {
        let want = expected();
        let v30 = files(&want)
            .into_iter()
            .find(|f| f["dataset"] == "video-v3.0")
            .unwrap();
        let path = fixtures()
            .join("video-v3.0")
            .join(v30["video"].as_str().unwrap());
        let mut reader = VideoReader::open(&path).unwrap();
        let n = reader.frame_count();
        let in_order: Vec<_> = (0..n).map(|f| reader.frame_yuv(f).unwrap()).collect();
        // Backwards, and jumps forward over keyframes: each restarts from a keyframe.
        let mut order: Vec<usize> = (0..n).rev().collect();
        order.extend([0, 9, 3, 15, 15, 1]);
        for f in order {
            assert_eq!(reader.frame_yuv(f).unwrap(), in_order[f], "frame {f}");
        }
        let e = reader.frame_yuv(n).unwrap_err();
        assert!(e.to_string().contains(&format!("{n} frames")), "{e}");
    }

    #[test]
    fn video_datasets_read_like_image_datasets_with_each_row_on_its_frame() {
        let want = expected();
        let (w, h, _, rgb_size) = sizes(&want);
        let key = want["key"].as_str().unwrap();
        let lengths: Vec<usize> = want["lengths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|n| n.as_u64().unwrap() as usize)
            .collect();
        let pixels = |dataset: &str, video: &str| {
            let file = files(&want)
                .into_iter()
                .find(|f| f["dataset"] == dataset && f["video"].as_str().unwrap().ends_with(video))
                .unwrap();
            std::fs::read(fixtures().join(file["rgb"].as_str().unwrap())).unwrap()
        };
        for name in ["video-v2.1", "video-v3.0"] {
            let dataset = LeRobotDataset::open(&fixtures().join(name)).unwrap();
            assert_eq!(dataset.image_keys(), vec![key.to_string()], "{name}");
            assert_eq!(dataset.video_keys(), vec![key.to_string()], "{name}");
            let mut offset = 0;
            for (e, &n) in lengths.iter().enumerate() {
                let episode = dataset.read_episode(e).unwrap();
                assert!(episode.is_video(key));
                // The vectors are the image fixture's.
                let state = episode.vector("observation.state").unwrap().row(n - 1);
                assert_eq!(state[0], e as f32 * 100.0 + (n - 1) as f32, "{name}");
                let (rgb, first) = if name == "video-v2.1" {
                    (pixels(name, &format!("episode_{e:06}.mp4")), 0)
                } else {
                    (pixels(name, "file-000.mp4"), offset)
                };
                for f in 0..n {
                    let image = episode.image(key, f).unwrap();
                    assert_eq!((image.width as usize, image.height as usize), (w, h));
                    let k = first + f;
                    let want = &rgb[k * rgb_size..(k + 1) * rgb_size];
                    let worst = image
                        .rgb
                        .iter()
                        .zip(want)
                        .map(|(a, b)| a.abs_diff(*b))
                        .max();
                    assert!(worst <= Some(3), "{name} episode {e} frame {f}: {worst:?}");
                }
                let err = episode.image_png(key, 0).unwrap_err().to_string();
                assert!(err.contains("video stream"), "{err}");
                offset += n;
            }
            assert_eq!(dataset.validate_images().unwrap(), offset, "{name}");
            // Vectors alone never open the videos.
            assert!(!dataset.read_episode_vectors(0).unwrap().is_video(key));
        }
    }

    fn episode_error(root: &Path, episode: usize) -> (DataError, String) {
        let dataset = LeRobotDataset::open(root).unwrap();
        let e = dataset.read_episode(episode).unwrap_err();
        let text = e.to_string();
        (e, text)
    }

    #[test]
    fn broken_videos_are_refused_naming_the_file_episode_camera_and_timestamp() {
        let want = expected();
        let key = want["key"].as_str().unwrap();
        let corrupt = &want["corrupt"];
        let dir = fixtures().join("video-corrupt");

        let (e, text) = episode_error(&dir.join("truncated"), 1);
        let file = corrupt["truncated"]["file"].as_str().unwrap();
        assert!(matches!(e, DataError::Video { .. }), "{text}");
        assert!(
            text.contains(file)
                && text.contains("episode 1")
                && text.contains(key)
                && text.contains("truncated"),
            "{text}"
        );
        // The episodes before it are unharmed.
        let dataset = LeRobotDataset::open(&dir.join("truncated")).unwrap();
        dataset.read_episode(0).unwrap().image(key, 4).unwrap();

        let (_, text) = episode_error(&dir.join("off-tolerance"), 1);
        assert!(
            text.contains("episode 1")
                && text.contains("frame 0 (timestamp 0.025000 s")
                && text.contains("tolerance is 0.0001 s"),
            "{text}"
        );

        let (_, text) = episode_error(&dir.join("missing-video"), 2);
        let file = corrupt["missing-video"]["file"].as_str().unwrap();
        assert!(text.contains(file) && text.contains("missing"), "{text}");

        let (_, text) = episode_error(&fixtures().join("video-h264-v2.1"), 0);
        assert!(
            text.contains("episode_000000.mp4")
                && text.contains(key)
                && text.contains("H.264 (avc1)")
                && text.contains("AV1 only"),
            "{text}"
        );
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            let target = to.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                copy_dir(&entry.path(), &target);
            } else {
                std::fs::copy(entry.path(), target).unwrap();
            }
        }
    }

    #[test]
    fn a_stream_whose_size_disagrees_with_info_json_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let root: PathBuf = dir.path().join("swapped");
        copy_dir(&fixtures().join("video-v2.1"), &root);
        let info_path = root.join("meta/info.json");
        let mut info: Value =
            serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
        info["features"]["observation.images.top"]["shape"] = serde_json::json!([48, 32, 3]);
        info["video_path"] = Value::Null;
        std::fs::write(&info_path, info.to_string()).unwrap();
        let e = LeRobotDataset::open(&root).unwrap_err().to_string();
        assert!(e.contains("video_path is null"), "{e}");
        info["video_path"] =
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4".into();
        std::fs::write(&info_path, info.to_string()).unwrap();
        let (_, text) = episode_error(&root, 0);
        assert!(
            text.contains("the stream is 48x32 but info.json's shape [48, 32, 3] says 32x48"),
            "{text}"
        );
    }
}
