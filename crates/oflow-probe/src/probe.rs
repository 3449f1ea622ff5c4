//! The probe over a dataset and its latent cache: per task, per scene quantity, how well a
//! linear map of one frame's frozen patch latents (every token, flattened) predicts the
//! quantity's position, with λ chosen on validation episodes and R² on disjoint test episodes.
//!
//! Quantities come from the dataset's `observation.environment_state` names: every pair
//! `<q>_x`, `<q>_y` is one quantity `<q>`, and a `<q>_present` entry, if any, limits it to the
//! frames where it is 1. Tasks come from `meta/oflow_sim.json` (the simulator's provenance)
//! or, failing that, from each episode's instruction. What it does not do: encode images (the
//! cache holds the latents) or judge the numbers (the report does).

use std::collections::BTreeMap;
use std::path::Path;

use oflow_data::{DatasetIdentity, ENV_STATE_KEY, LeRobotDataset};
use oflow_latents::LatentCache;
use serde::Serialize;

use crate::ProbeError;
use crate::ridge::{Rows, default_lambdas, fit_ridge};

/// Settings of [`probe`].
#[derive(Debug, Clone, PartialEq)]
pub struct ProbeOptions {
    /// Fractions of each task's episodes for training and validation (in episode order); the
    /// rest are the test episodes. Default 0.6 and 0.2.
    pub train_fraction: f64,
    /// See [`Self::train_fraction`].
    pub val_fraction: f64,
    /// Use every `stride`-th frame (1: all), to bound memory for wide encoders.
    pub stride: usize,
    /// λ candidates; empty: [`default_lambdas`] for the latent width.
    pub lambdas: Vec<f64>,
    /// Give the map the episode's instruction too: the features become `z ⊗ [1, w]`, with `w`
    /// the one-hot of every word that varies between the task's instructions (by position),
    /// so a separate linear read-out can serve each named object, zone or marker. Without it,
    /// a quantity that the instruction picks among look-alikes (the named block of two) is
    /// out of reach of any image encoder.
    pub condition_on_instruction: bool,
}

impl Default for ProbeOptions {
    fn default() -> Self {
        Self {
            train_fraction: 0.6,
            val_fraction: 0.2,
            stride: 1,
            lambdas: Vec::new(),
            condition_on_instruction: false,
        }
    }
}

/// One quantity of one task.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct QuantityProbe {
    /// The quantity (`gripper`, `object`, `goal`, ...).
    pub quantity: String,
    /// Frames used from the train, validation and test episodes.
    pub frames: [usize; 3],
    /// Selected λ.
    pub lambda: f64,
    /// Validation R² at that λ.
    pub val_r2: f64,
    /// Test R² at that λ.
    pub test_r2: f64,
}

/// Every quantity of one task.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskProbe {
    /// Task name.
    pub task: String,
    /// Dataset indices of the train, validation and test episodes.
    pub episodes: [Vec<usize>; 3],
    /// Probed quantities, in environment-state order.
    pub quantities: Vec<QuantityProbe>,
    /// Quantities left out, with why (absent in this task, constant, too few frames).
    pub skipped: Vec<(String, String)>,
}

/// What [`probe`] measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeReport {
    /// The encoder, as the cache records it (kind and label).
    pub encoder: String,
    /// Features per frame (tokens × width), before any instruction conditioning.
    pub features: usize,
    /// Whether the read-out also saw the instruction ([`ProbeOptions::condition_on_instruction`]).
    pub instruction_conditioned: bool,
    /// Per task, in order of first appearance.
    pub tasks: Vec<TaskProbe>,
}

/// A quantity's indices in the environment state.
struct Quantity {
    name: String,
    x: usize,
    y: usize,
    present: Option<usize>,
}

fn quantities(names: &[String]) -> Vec<Quantity> {
    let find = |n: &str| names.iter().position(|m| m == n);
    names
        .iter()
        .enumerate()
        .filter_map(|(x, n)| {
            let q = n.strip_suffix("_x")?;
            Some(Quantity {
                name: q.to_string(),
                x,
                y: find(&format!("{q}_y"))?,
                present: find(&format!("{q}_present")),
            })
        })
        .collect()
}

/// Task of every episode (by dataset index): `meta/oflow_sim.json` when present, else the
/// episode's first instruction.
///
/// # Errors
/// A provenance file that does not parse or lacks `episodes[].{episode_index, task}`.
pub fn episode_tasks(dataset: &LeRobotDataset) -> Result<BTreeMap<usize, String>, ProbeError> {
    let provenance = dataset.root().join("meta/oflow_sim.json");
    if provenance.exists() {
        let text = std::fs::read_to_string(&provenance).map_err(|e| ProbeError::Input {
            path: provenance.clone(),
            message: e.to_string(),
        })?;
        let bad = |m: &str| ProbeError::Input {
            path: provenance.clone(),
            message: m.to_string(),
        };
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bad(&e.to_string()))?;
        let episodes = value["episodes"]
            .as_array()
            .ok_or_else(|| bad("no 'episodes' list"))?;
        return episodes
            .iter()
            .map(|e| {
                let index = e["episode_index"]
                    .as_u64()
                    .ok_or_else(|| bad("an episode without 'episode_index'"))?;
                let task = e["task"]
                    .as_str()
                    .ok_or_else(|| bad("an episode without 'task'"))?;
                Ok((index as usize, task.to_string()))
            })
            .collect();
    }
    Ok(dataset
        .episodes()
        .iter()
        .map(|e| (e.index, e.tasks.first().cloned().unwrap_or_default()))
        .collect())
}

/// The dataset's episodes grouped by task ([`episode_tasks`]): each task with the positions
/// (in [`LeRobotDataset::episodes`]) of its episodes, tasks in order of first appearance.
///
/// # Errors
/// As [`episode_tasks`].
pub fn episodes_by_task(dataset: &LeRobotDataset) -> Result<Vec<(String, Vec<usize>)>, ProbeError> {
    let tasks = episode_tasks(dataset)?;
    let mut groups: Vec<(String, Vec<usize>)> = Vec::new();
    for (position, meta) in dataset.episodes().iter().enumerate() {
        let task = tasks.get(&meta.index).cloned().unwrap_or_default();
        match groups.iter_mut().find(|(t, _)| *t == task) {
            Some((_, positions)) => positions.push(position),
            None => groups.push((task, vec![position])),
        }
    }
    Ok(groups)
}

/// The first instruction of the episode at `position`.
fn instruction(dataset: &LeRobotDataset, position: usize) -> String {
    dataset.episodes()[position]
        .tasks
        .first()
        .cloned()
        .unwrap_or_default()
}

/// The words that vary between a task's instructions, by position: `(position, word)` pairs,
/// each one column of the conditioning one-hot.
#[derive(Debug, Default)]
struct InstructionSlots {
    vocabulary: Vec<(usize, String)>,
}

impl InstructionSlots {
    fn new(instructions: impl Iterator<Item = String>) -> Self {
        let split: Vec<Vec<String>> = instructions
            .map(|i| i.split_whitespace().map(str::to_lowercase).collect())
            .collect();
        let longest = split.iter().map(Vec::len).max().unwrap_or(0);
        let mut vocabulary = Vec::new();
        for pos in 0..longest {
            let mut seen: Vec<String> = split.iter().filter_map(|w| w.get(pos).cloned()).collect();
            seen.sort();
            seen.dedup();
            if seen.len() > 1 {
                vocabulary.extend(seen.into_iter().map(|w| (pos, w)));
            }
        }
        Self { vocabulary }
    }

    fn len(&self) -> usize {
        self.vocabulary.len()
    }

    /// Columns of the one-hot that `instruction` switches on.
    fn active(&self, instruction: &str) -> Vec<usize> {
        let words: Vec<String> = instruction
            .split_whitespace()
            .map(str::to_lowercase)
            .collect();
        self.vocabulary
            .iter()
            .enumerate()
            .filter(|(_, (pos, w))| words.get(*pos) == Some(w))
            .map(|(i, _)| i)
            .collect()
    }
}

/// Probe the latents of `cache` (made from `dataset`) for every quantity of every task.
///
/// # Errors
/// The dataset has no `observation.environment_state`, the cache was made from other data,
/// a task has fewer than three episodes, or reading fails.
pub fn probe(
    dataset: &LeRobotDataset,
    cache: &LatentCache,
    options: &ProbeOptions,
) -> Result<ProbeReport, ProbeError> {
    let root = dataset.root().to_path_buf();
    let feature =
        dataset
            .features()
            .get(ENV_STATE_KEY)
            .ok_or_else(|| ProbeError::NoEnvironmentState {
                dataset: root.clone(),
            })?;
    let names: Vec<String> =
        serde_json::from_value(feature.names.clone()).map_err(|_| ProbeError::Input {
            path: root.join("meta/info.json"),
            message: format!("'{ENV_STATE_KEY}' has no list of names"),
        })?;
    let qs = quantities(&names);
    if qs.is_empty() {
        return Err(ProbeError::Input {
            path: root.join("meta/info.json"),
            message: format!(
                "'{ENV_STATE_KEY}' names no position pair '<q>_x', '<q>_y' (names: {names:?})"
            ),
        });
    }
    let identity = DatasetIdentity::of(dataset)?;
    cache.check_dataset(&identity)?;
    let fractions_ok = options.train_fraction > 0.0
        && options.val_fraction > 0.0
        && options.train_fraction + options.val_fraction < 1.0;
    if !fractions_ok || options.stride == 0 {
        return Err(ProbeError::Shape(format!(
            "train fraction {} and validation fraction {} must be positive with a sum below 1, and the stride ({}) at least 1",
            options.train_fraction, options.val_fraction, options.stride
        )));
    }
    let features = cache.manifest().tokens_per_frame() * cache.manifest().dim;
    let mut report = Vec::new();
    for (task, positions) in episodes_by_task(dataset)? {
        let n = positions.len();
        if n < 3 {
            return Err(ProbeError::Shape(format!(
                "task '{task}' has {n} episodes in {}: a probe needs at least 3 (train, validation, test)",
                root.display()
            )));
        }
        let n_train = ((n as f64 * options.train_fraction).round() as usize).clamp(1, n - 2);
        let n_val = ((n as f64 * options.val_fraction).round() as usize).clamp(1, n - 1 - n_train);
        let splits = [
            &positions[..n_train],
            &positions[n_train..n_train + n_val],
            &positions[n_train + n_val..],
        ];
        let slots = if options.condition_on_instruction {
            InstructionSlots::new(positions.iter().map(|&p| instruction(dataset, p)))
        } else {
            InstructionSlots::default()
        };
        // Features and environment states of every used frame, per split.
        let mut x: [Vec<f32>; 3] = Default::default();
        let mut words: [Vec<Vec<usize>>; 3] = Default::default();
        let mut env: [Vec<f32>; 3] = Default::default();
        let mut episodes: [Vec<usize>; 3] = Default::default();
        for (s, split) in splits.iter().enumerate() {
            for &position in split.iter() {
                let meta = &dataset.episodes()[position];
                episodes[s].push(meta.index);
                let vectors = dataset.read_episode_vectors(position)?;
                let column = vectors.vector(ENV_STATE_KEY)?;
                let mut latents = cache.episode(meta.index)?;
                let frames: Vec<usize> = (0..column.len()).step_by(options.stride).collect();
                x[s].extend(latents.frames(&frames)?);
                let active = slots.active(&instruction(dataset, position));
                for &f in &frames {
                    env[s].extend_from_slice(column.row(f));
                    words[s].push(active.clone());
                }
            }
        }
        let dims = names.len();
        let mut probes = Vec::new();
        let mut skipped = Vec::new();
        for q in &qs {
            let mut xs: [Vec<f32>; 3] = Default::default();
            let mut ys: [Vec<f32>; 3] = Default::default();
            for s in 0..3 {
                for (row, e) in env[s].chunks_exact(dims).enumerate() {
                    if q.present.is_some_and(|p| e[p] != 1.0) {
                        continue;
                    }
                    let z = &x[s][row * features..(row + 1) * features];
                    xs[s].extend_from_slice(z);
                    // z ⊗ one-hot: a copy of z in the block of each active word, zeros elsewhere.
                    for v in 0..slots.len() {
                        if words[s][row].contains(&v) {
                            xs[s].extend_from_slice(z);
                        } else {
                            xs[s].extend(std::iter::repeat_n(0.0, features));
                        }
                    }
                    ys[s].extend_from_slice(&[e[q.x], e[q.y]]);
                }
            }
            let counts = [0, 1, 2].map(|s| ys[s].len() / 2);
            if counts[0] < 2 || counts[1] == 0 || counts[2] == 0 {
                let why = if counts.iter().all(|c| *c == 0) {
                    "absent in this task".to_string()
                } else {
                    format!("too few frames (train, validation, test: {counts:?})")
                };
                skipped.push((q.name.clone(), why));
                continue;
            }
            let varies = |y: &[f32]| y.chunks_exact(2).any(|p| p != &y[..2]);
            if !varies(&ys[2]) || !varies(&ys[1]) {
                skipped.push((q.name.clone(), "constant within a split".into()));
                continue;
            }
            let rows = |s: usize| Rows {
                x: &xs[s],
                y: &ys[s],
            };
            let width = features * (1 + slots.len());
            let lambdas: Vec<f64> = if options.lambdas.is_empty() {
                default_lambdas(width)
            } else {
                options.lambdas.clone()
            };
            let fit = fit_ridge(width, 2, rows(0), rows(1), rows(2), &lambdas)?;
            probes.push(QuantityProbe {
                quantity: q.name.clone(),
                frames: counts,
                lambda: fit.lambda,
                val_r2: fit.val_r2,
                test_r2: fit.test_r2,
            });
        }
        report.push(TaskProbe {
            task,
            episodes,
            quantities: probes,
            skipped,
        });
    }
    let encoder = &cache.manifest().encoder;
    Ok(ProbeReport {
        encoder: format!("{} '{}'", encoder.kind, encoder.label),
        features,
        instruction_conditioned: options.condition_on_instruction,
        tasks: report,
    })
}

/// Open `dataset` and `cache` and [`probe`] them.
///
/// # Errors
/// As [`probe`], and when either cannot be opened.
pub fn probe_paths(
    dataset: &Path,
    cache: &Path,
    options: &ProbeOptions,
) -> Result<ProbeReport, ProbeError> {
    let dataset = LeRobotDataset::open(dataset)?;
    let cache = LatentCache::open(cache)?;
    probe(&dataset, &cache, options)
}
