//! `oflow dataset ...`: inspect LeRobot datasets, and write one decoded camera frame.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;
use oflow_data::{LeRobotDataset, StatsAccumulator};
use serde_json::json;

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Counts, features and statistics of a dataset.
    Inspect {
        /// Dataset root (the folder holding meta/ and data/).
        dir: PathBuf,
        /// Print a JSON object to stdout.
        #[arg(long)]
        json: bool,
        /// Write a contact sheet: the first frame of up to 16 episodes, per camera.
        #[arg(long)]
        contact_sheet: Option<PathBuf>,
        /// Decode every image (full integrity check).
        #[arg(long)]
        validate: bool,
    },
    /// Write one decoded camera frame as PNG (PNG-in-parquet or video cameras alike).
    Frame {
        /// Dataset root (the folder holding meta/ and data/).
        dir: PathBuf,
        /// Episode index (as in episode_index).
        #[arg(long)]
        episode: usize,
        /// Frame within the episode (frame_index).
        #[arg(long)]
        frame: usize,
        /// Camera feature key; needed when the dataset has several.
        #[arg(long)]
        camera: Option<String>,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
    },
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    let (dir, json, contact_sheet, validate) = match cmd {
        DatasetCommand::Inspect {
            dir,
            json,
            contact_sheet,
            validate,
        } => (dir, json, contact_sheet, validate),
        DatasetCommand::Frame {
            dir,
            episode,
            frame,
            camera,
            out,
        } => return write_frame(&dir, episode, frame, camera.as_deref(), &out),
    };
    let dataset =
        LeRobotDataset::open(&dir).with_context(|| format!("opening dataset {}", dir.display()))?;
    let keys = dataset.vector_keys();
    let mut accs: Vec<StatsAccumulator> = keys
        .iter()
        .map(|k| StatsAccumulator::new(dataset.features()[k].numel()))
        .collect();
    let bar = crate::progress(dataset.num_episodes() as u64, "inspect");
    for i in 0..dataset.num_episodes() {
        let episode = dataset.read_episode_vectors(i)?;
        for (key, acc) in keys.iter().zip(&mut accs) {
            acc.push_rows(&episode.vector(key)?.data);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let stats: serde_json::Map<String, serde_json::Value> = keys
        .iter()
        .zip(accs)
        .map(|(k, a)| {
            (
                k.clone(),
                serde_json::to_value(a.finish()).expect("stats serialize"),
            )
        })
        .collect();
    let validated = if validate {
        Some(dataset.validate_images()?)
    } else {
        None
    };
    if let Some(path) = &contact_sheet {
        for camera in dataset.image_keys() {
            let mut images = Vec::new();
            for i in 0..dataset.num_episodes().min(16) {
                images.push(dataset.read_episode(i)?.image(&camera, 0)?);
            }
            let tiles: Vec<_> = images
                .iter()
                .map(|im| (im.width, im.height, im.rgb.as_slice()))
                .collect();
            let (w, h, rgb) = crate::tile(&tiles, 4);
            let out = if dataset.image_keys().len() == 1 {
                path.clone()
            } else {
                path.with_file_name(format!(
                    "{}-{camera}.png",
                    path.file_stem().unwrap_or_default().to_string_lossy()
                ))
            };
            crate::write_png(&out, w, h, &rgb)?;
        }
    }
    let lengths: Vec<usize> = dataset.episodes().iter().map(|e| e.length).collect();
    let features: serde_json::Map<String, serde_json::Value> = dataset
        .features()
        .iter()
        .map(|(k, f)| {
            (
                k.clone(),
                json!({"dtype": f.dtype, "shape": f.shape, "names": f.names}),
            )
        })
        .collect();
    let report = json!({
        "path": dir,
        "codebase_version": dataset.version().as_str(),
        "fps": dataset.fps(),
        "robot_type": dataset.info().robot_type,
        "episodes": dataset.num_episodes(),
        "frames": dataset.num_frames(),
        "tasks": dataset.tasks().len(),
        "task_names": dataset.tasks(),
        "episode_length": {
            "min": lengths.iter().min(), "max": lengths.iter().max(),
            "mean": lengths.iter().sum::<usize>() as f64 / lengths.len().max(1) as f64,
        },
        "features": features,
        "stats": stats,
        "images_validated": validated,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    eprintln!(
        "{} ({}, {} fps)",
        dir.display(),
        dataset.version().as_str(),
        dataset.fps()
    );
    eprintln!(
        "  {} episodes, {} frames (length {}..{}), {} tasks",
        dataset.num_episodes(),
        dataset.num_frames(),
        lengths.iter().min().unwrap_or(&0),
        lengths.iter().max().unwrap_or(&0),
        dataset.tasks().len()
    );
    for (i, t) in dataset.tasks().iter().enumerate() {
        eprintln!("  task {i}: {t}");
    }
    eprintln!("  features:");
    for (k, f) in dataset.features() {
        eprintln!("    {k:<28} {:<8} {:?}", f.dtype, f.shape);
    }
    for (k, s) in &stats {
        let fmt = |v: &serde_json::Value| {
            v.as_array()
                .map(|a| {
                    a.iter()
                        .map(|x| format!("{:.3}", x.as_f64().unwrap_or(f64::NAN)))
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .unwrap_or_default()
        };
        eprintln!(
            "  {k}: mean [{}] std [{}] min [{}] max [{}]",
            fmt(&s["mean"]),
            fmt(&s["std"]),
            fmt(&s["min"]),
            fmt(&s["max"])
        );
    }
    if let Some(n) = validated {
        eprintln!("  decoded {n} images: all valid");
    }
    if let Some(p) = contact_sheet {
        eprintln!("  contact sheet: {}", p.display());
    }
    Ok(())
}

/// `oflow dataset frame`: decode camera `camera` of `episode` at `frame` and write it as PNG.
fn write_frame(
    dir: &std::path::Path,
    episode: usize,
    frame: usize,
    camera: Option<&str>,
    out: &std::path::Path,
) -> Result<()> {
    let dataset =
        LeRobotDataset::open(dir).with_context(|| format!("opening dataset {}", dir.display()))?;
    let keys = dataset.image_keys();
    let camera = match (camera, keys.as_slice()) {
        (Some(key), _) if keys.iter().any(|k| k == key) => key.to_string(),
        (Some(key), _) => anyhow::bail!(
            "{}: no camera '{key}' (cameras: {})",
            dir.display(),
            keys.join(", ")
        ),
        (None, [only]) => only.clone(),
        (None, []) => anyhow::bail!("{}: the dataset has no camera features", dir.display()),
        (None, _) => anyhow::bail!(
            "{}: several cameras ({}): choose one with --camera",
            dir.display(),
            keys.join(", ")
        ),
    };
    let position = dataset
        .episodes()
        .iter()
        .position(|m| m.index == episode)
        .with_context(|| {
            format!(
                "{}: no episode {episode} (the dataset has {} episodes)",
                dir.display(),
                dataset.num_episodes()
            )
        })?;
    let image = dataset.read_episode(position)?.image(&camera, frame)?;
    crate::write_png(out, image.width, image.height, &image.rgb)?;
    eprintln!(
        "{}: episode {episode}, frame {frame}, {camera} ({}x{})",
        out.display(),
        image.width,
        image.height
    );
    Ok(())
}
