//! `oflow open-loop`: a policy's error on recorded demonstrations (held out from its training
//! data), per task: the mean squared error of the first action and of the whole chunk against
//! the expert's, in the data's units, steps past an episode's end left out. Overfitting shows
//! here before closed loop: a policy that fits its training frames but not these will not act.
//!
//! `--swap-images` shows every frame the image of the same frame (clamped) of the next episode
//! of its task, with the same states, instructions and sampling noise: a policy that reads its
//! camera gets worse, one that ignores it (copying the motion in its state, say) scores the
//! same to the third decimal.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use oflow_data::{ACTION_KEY, LeRobotDataset, action_chunk};
use oflow_encoder::RgbRef;
use oflow_policy::PolicyInput;
use serde_json::json;

#[derive(Args)]
pub struct OpenLoopArgs {
    /// The policy file.
    #[arg(long)]
    policy: PathBuf,
    /// Demonstrations to compare with (not the training data, for a held-out error).
    #[arg(long)]
    dataset: PathBuf,
    /// Use every N-th frame.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Observations per policy call.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Seed of the sampling noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    folders: crate::policy_cmd::WeightFolders,
    /// Show each frame the image of the same frame of the next episode of its task (states,
    /// instructions and noise unchanged): an unchanged error means the policy ignores its camera.
    #[arg(long)]
    swap_images: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

/// Running sums of one task.
#[derive(Default)]
struct Errors {
    frames: usize,
    first_sq: f64,
    first_n: usize,
    chunk_sq: f64,
    chunk_n: usize,
}

pub fn run(args: OpenLoopArgs) -> Result<()> {
    if args.stride == 0 || args.batch == 0 {
        bail!("--stride and --batch must be at least 1");
    }
    let policy = crate::policy_cmd::load_policy(&args.policy, &args.folders, &args.device)
        .with_context(|| format!("loading the policy {}", args.policy.display()))?;
    let dataset = LeRobotDataset::open(&args.dataset)?;
    let state_key = policy.spec().observation.state_key();
    if !dataset.features().contains_key(state_key) {
        bail!(
            "{}: the policy reads '{state_key}', which the dataset does not record",
            args.dataset.display()
        );
    }
    let image_key = match dataset.image_keys().as_slice() {
        [one] => one.clone(),
        keys => bail!(
            "{}: open-loop evaluation needs exactly one camera, the dataset has {keys:?}",
            args.dataset.display()
        ),
    };
    let groups = oflow_probe::probe::episodes_by_task(&dataset)?;
    // Episodes are visited in dataset order; each adds to its task's sums.
    let mut group_of = vec![0; dataset.num_episodes()];
    for (g, (_, positions)) in groups.iter().enumerate() {
        positions.iter().for_each(|&p| group_of[p] = g);
    }
    let (horizon, dim) = (policy.horizon(), policy.action_dim());
    let mut per_task: Vec<Errors> = groups.iter().map(|_| Errors::default()).collect();
    let bar = crate::progress(dataset.num_episodes() as u64, "open-loop");
    let mut call = 0u64;
    for (position, meta) in dataset.episodes().iter().enumerate() {
        let episode = dataset.read_episode(position)?;
        let states = episode.vector(state_key)?;
        let actions = episode.vector(ACTION_KEY)?;
        if actions.dim != dim || states.dim != policy.state_dim() {
            bail!(
                "{} episode {}: '{state_key}' has {} values and '{ACTION_KEY}' {}, the policy takes {} and gives {}",
                args.dataset.display(),
                meta.index,
                states.dim,
                actions.dim,
                policy.state_dim(),
                dim
            );
        }
        let instruction = meta.tasks.first().cloned().unwrap_or_default();
        let donor = if args.swap_images {
            let same_task = &groups[group_of[position]].1;
            let at = same_task.iter().position(|&p| p == position).unwrap_or(0);
            let next = same_task[(at + 1) % same_task.len()];
            if next == position {
                bail!(
                    "{}: --swap-images needs at least two episodes of task '{}'",
                    args.dataset.display(),
                    groups[group_of[position]].0
                );
            }
            Some(dataset.read_episode(next)?)
        } else {
            None
        };
        let frames: Vec<usize> = (0..episode.length).step_by(args.stride).collect();
        let image_at = |f: usize| match &donor {
            Some(d) => d.image(&image_key, f.min(d.length - 1)),
            None => episode.image(&image_key, f),
        };
        // Earlier frames for a foresight with a history, oldest first, clamped to frame 0.
        let (past, history_stride) = (policy.history_frames() - 1, policy.history_stride());
        for group in frames.chunks(args.batch) {
            let images = group
                .iter()
                .map(|&f| image_at(f))
                .collect::<Result<Vec<_>, _>>()?;
            let earlier = group
                .iter()
                .map(|&f| {
                    (1..=past)
                        .rev()
                        .map(|k| image_at(f.saturating_sub(k * history_stride)))
                        .collect::<Result<Vec<_>, _>>()
                })
                .collect::<Result<Vec<_>, _>>()?;
            let histories: Vec<Vec<RgbRef<'_>>> = earlier
                .iter()
                .map(|h| {
                    h.iter()
                        .map(|image| RgbRef {
                            width: image.width,
                            height: image.height,
                            data: &image.rgb,
                        })
                        .collect()
                })
                .collect();
            let inputs: Vec<PolicyInput<'_>> = group
                .iter()
                .zip(&images)
                .zip(&histories)
                .map(|((&f, image), history)| PolicyInput {
                    image: RgbRef {
                        width: image.width,
                        height: image.height,
                        data: &image.rgb,
                    },
                    state: states.row(f),
                    instruction: &instruction,
                    history,
                })
                .collect();
            let out = policy.infer(&inputs, args.seed ^ (call << 20))?;
            call += 1;
            let errors = &mut per_task[group_of[position]];
            for (&f, predicted) in group.iter().zip(&out.actions) {
                let truth = action_chunk(actions, f, horizon);
                errors.frames += 1;
                for k in 0..horizon {
                    if !truth.mask[k] {
                        continue;
                    }
                    for d in 0..dim {
                        let e = (predicted[k * dim + d] - truth.actions[k * dim + d]) as f64;
                        errors.chunk_sq += e * e;
                        errors.chunk_n += 1;
                        if k == 0 {
                            errors.first_sq += e * e;
                            errors.first_n += 1;
                        }
                    }
                }
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut report = serde_json::Map::new();
    let mut total = Errors::default();
    for ((task, _), e) in groups.iter().zip(&per_task) {
        report.insert(
            task.clone(),
            json!({"frames": e.frames, "first_action_mse": e.first_sq / e.first_n.max(1) as f64,
                   "chunk_mse": e.chunk_sq / e.chunk_n.max(1) as f64}),
        );
        total.frames += e.frames;
        total.first_sq += e.first_sq;
        total.first_n += e.first_n;
        total.chunk_sq += e.chunk_sq;
        total.chunk_n += e.chunk_n;
    }
    let summary = json!({
        "policy": args.policy.display().to_string(),
        "dataset": args.dataset.display().to_string(),
        "variant": policy.spec().variant.name(),
        "observation": policy.spec().observation.name(),
        "images": if args.swap_images { "swapped with the next episode of the task" } else { "own" },
        "tasks": report,
        "frames": total.frames,
        "first_action_mse": total.first_sq / total.first_n.max(1) as f64,
        "chunk_mse": total.chunk_sq / total.chunk_n.max(1) as f64,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        if args.swap_images {
            eprintln!("images swapped with the next episode of each task");
        }
        for (task, _) in &groups {
            let r = &summary["tasks"][task];
            eprintln!(
                "{task:<14} first action MSE {:.4}, chunk MSE {:.4} over {} frames",
                r["first_action_mse"].as_f64().unwrap_or(f64::NAN),
                r["chunk_mse"].as_f64().unwrap_or(f64::NAN),
                r["frames"]
            );
        }
        eprintln!(
            "all tasks      first action MSE {:.4}, chunk MSE {:.4} over {} frames",
            summary["first_action_mse"].as_f64().unwrap_or(f64::NAN),
            summary["chunk_mse"].as_f64().unwrap_or(f64::NAN),
            total.frames
        );
    }
    Ok(())
}
