//! Policy-driven episodes labeled by the scripted expert (DAgger, Ross et al., 2011), for
//! `oflow sim collect --dagger-policy`.
//!
//! A policy trained on expert demonstrations only ever saw the expert's narrow path, so it
//! does not know what to do once its own small errors take it off that path (a grasp closed
//! beside a rolling ball, a block pushed askew). Here the policy drives the simulator, batched
//! over a task's episodes as `oflow eval` does, and every frame it visits is recorded with the
//! action the expert wants at that state ([`oflow_sim::Expert::intended`]). Trained on together
//! with the demonstrations, those frames teach the recovery the demonstrations lack. This
//! module runs and records the episodes; writing them into a dataset is `oflow sim collect`'s.
//!
//! A policy that acts in chunks trains on each frame's next 16 recorded actions, not on one.
//! Where the policy drives, those later labels are the expert's wishes at states the
//! *policy's* later actions reached: after a catch, a policy that lets the ball go has its
//! hold labeled "hold, then open and chase". With `--dagger-takeover` the policy drives only
//! up to a step drawn per episode, the expert drives from there, and only the expert's part is
//! recorded: every recorded chunk is then the expert's own plan from its frame, and the first
//! frame is a state the policy led to.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::Args;
use oflow_data::FrameRecord;
use oflow_policy::Policy;
use oflow_sim::{Env, EnvConfig, Expert, Task};
use serde_json::json;

use crate::policy_cmd::{RecentFrames, WeightFolders, check_sim_policy, infer_active, load_policy};

/// `oflow sim collect`'s DAgger options.
#[derive(Args, Clone, Debug, Default)]
pub struct DaggerArgs {
    /// After the demonstrations, record episodes driven by this policy
    /// (RUN/policy.safetensors), each frame labeled with the expert's action at that state.
    #[arg(long, value_name = "POLICY")]
    pub dagger_policy: Option<PathBuf>,
    /// Policy-driven episodes per task, successful or not.
    #[arg(long, default_value_t = 100, requires = "dagger_policy")]
    pub dagger_episodes: usize,
    /// First seed of the policy-driven episodes (episode k uses seed + k); keep them apart
    /// from the demonstrations' and the evaluation's seeds.
    #[arg(long, default_value_t = 1_000, requires = "dagger_policy")]
    pub dagger_seed: u64,
    /// Actions executed per predicted chunk (`oflow eval --exec-horizon`).
    #[arg(long, default_value_t = 8, requires = "dagger_policy")]
    pub dagger_exec_horizon: usize,
    /// The policy sampler's initial noise scale (`oflow eval --noise-scale`; 0 is what the
    /// demo evaluates with).
    #[arg(long, default_value_t = 0.0, requires = "dagger_policy")]
    pub dagger_noise_scale: f32,
    /// Probability per step of executing the expert's action instead of the policy's (DAgger's
    /// β; 0: the policy alone drives).
    #[arg(long, default_value_t = 0.0, requires = "dagger_policy")]
    pub dagger_expert_mix: f32,
    /// The expert takes over each driven episode at a step drawn uniformly below the task's
    /// step limit, and only the frames from there on are recorded (see the module docs); an
    /// episode that ends first records nothing.
    #[arg(long, requires = "dagger_policy")]
    pub dagger_takeover: bool,
    /// Record only the driven episodes that ended solved (with `--dagger-takeover`: those the
    /// expert's recovery solved); the others are listed in the provenance, not recorded.
    #[arg(long, requires = "dagger_policy")]
    pub dagger_solved_only: bool,
    #[command(flatten)]
    pub folders: WeightFolders,
    /// Compute device of the policy.
    #[arg(long, default_value = "flex", requires = "dagger_policy")]
    pub dagger_device: String,
}

/// Policy-driven episodes stepped together: at 112 px a group's frames take about 1 GB.
pub const LOCKSTEP: usize = 300;

/// A loaded driving policy and how it drives.
pub struct Dagger {
    policy: Policy,
    path: PathBuf,
    sha256: String,
    episodes: usize,
    seed: u64,
    exec_horizon: usize,
    expert_mix: f32,
    noise_scale: f32,
    takeover: bool,
    solved_only: bool,
}

/// One recorded policy-driven episode.
pub struct DaggerEpisode {
    pub seed: u64,
    pub instruction: String,
    pub success: bool,
    /// With `--dagger-takeover`, the step at which the expert took over (the first recorded
    /// frame's step).
    pub takeover_step: Option<u32>,
    /// Observations as the driver saw them, actions the expert's labels (with a takeover,
    /// from the takeover step on; empty if the episode ended before it).
    pub frames: Vec<FrameRecord>,
}

impl Dagger {
    /// Load and check the policy the options name; `None` without `--dagger-policy`.
    pub fn from_args(args: &DaggerArgs) -> Result<Option<Self>> {
        let Some(path) = &args.dagger_policy else {
            return Ok(None);
        };
        if args.dagger_episodes == 0 {
            bail!("--dagger-episodes must be at least 1");
        }
        if args.dagger_exec_horizon == 0 {
            bail!("--dagger-exec-horizon must be at least 1");
        }
        if !(0.0..=1.0).contains(&args.dagger_expert_mix) {
            bail!(
                "--dagger-expert-mix {}: expected a probability in [0, 1]",
                args.dagger_expert_mix
            );
        }
        let mut policy = load_policy(path, &args.folders, &args.dagger_device)?;
        policy.set_noise_scale(args.dagger_noise_scale)?;
        check_sim_policy(
            &policy,
            path,
            "--dagger-exec-horizon",
            args.dagger_exec_horizon,
        )?;
        Ok(Some(Self {
            sha256: oflow_core::artifact::sha256_file(path)?,
            policy,
            path: path.clone(),
            episodes: args.dagger_episodes,
            seed: args.dagger_seed,
            exec_horizon: args.dagger_exec_horizon,
            expert_mix: args.dagger_expert_mix,
            noise_scale: args.dagger_noise_scale,
            takeover: args.dagger_takeover,
            solved_only: args.dagger_solved_only,
        }))
    }

    /// What the dataset's provenance records of it.
    pub fn provenance(&self, successes: &serde_json::Value) -> serde_json::Value {
        json!({
            "policy": self.path.display().to_string(),
            "policy_sha256": self.sha256,
            "episodes_per_task": self.episodes,
            "seed": self.seed,
            "exec_horizon": self.exec_horizon,
            "noise_scale": self.noise_scale,
            "expert_mix": self.expert_mix,
            "takeover": self.takeover,
            "solved_only": self.solved_only,
            "successes": successes,
        })
    }

    /// Policy-driven episodes per task.
    pub fn episodes(&self) -> usize {
        self.episodes
    }

    /// Whether an episode is recorded: it has frames, and it ended solved where
    /// `--dagger-solved-only` asks for that.
    pub fn records(&self, episode: &DaggerEpisode) -> bool {
        !episode.frames.is_empty() && (episode.success || !self.solved_only)
    }

    /// The policy file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Run the task's policy-driven episodes and hand each to `record`, in seed order. They
    /// run in lockstep groups of [`LOCKSTEP`] (one batched policy call per chunk), so that
    /// memory holds one group's frames, not every episode's.
    pub fn drive(
        &self,
        task: Task,
        image_size: u32,
        mut record: impl FnMut(DaggerEpisode) -> Result<()>,
    ) -> Result<()> {
        let end = self.seed + self.episodes as u64;
        let mut first = self.seed;
        while first < end {
            let last = end.min(first + LOCKSTEP as u64);
            for episode in self.drive_group(task, image_size, first..last)? {
                record(episode)?;
            }
            first = last;
        }
        Ok(())
    }

    /// The episodes of `seeds`, stepped in lockstep.
    fn drive_group(
        &self,
        task: Task,
        image_size: u32,
        seeds: std::ops::Range<u64>,
    ) -> Result<Vec<DaggerEpisode>> {
        let configs: Vec<EnvConfig> = seeds
            .map(|seed| EnvConfig::new(task, seed).with_image_size(image_size))
            .collect();
        let mut envs = configs
            .iter()
            .map(|c| Env::new(c.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        let mut experts: Vec<Expert> = configs.iter().map(Expert::new).collect();
        let takeovers: Vec<Option<u32>> = configs
            .iter()
            .map(|c| {
                self.takeover
                    .then(|| takeover_step(c.seed, task.step_limit()))
            })
            .collect();
        let mut frames: Vec<Vec<FrameRecord>> = vec![Vec::new(); envs.len()];
        let mut recent = RecentFrames::for_policy(&self.policy, &envs);
        let mut call = 0u64;
        loop {
            let active: Vec<usize> = (0..envs.len()).filter(|&i| !envs[i].done()).collect();
            if active.is_empty() {
                break;
            }
            let chunks =
                infer_active(&self.policy, &envs, &active, &recent, self.seed, task, call)?.actions;
            call += 1;
            for (chunk, &i) in chunks.iter().zip(&active) {
                for action in chunk.chunks_exact(3).take(self.exec_horizon) {
                    let env = &mut envs[i];
                    if env.done() {
                        break;
                    }
                    let step = env.step_count();
                    if takeovers[i].is_some_and(|t| step >= t) {
                        // The expert drives to the episode's end; the policy is not asked again.
                        while !env.done() {
                            let observation = env.observation();
                            let label = experts[i].intended(env);
                            frames[i].push(frame_record(env, observation, label));
                            env.step(label)?;
                        }
                        break;
                    }
                    let observation = env.observation();
                    let label = experts[i].intended(env);
                    let executed = if expert_turn(configs[i].seed, step as u64, self.expert_mix) {
                        label
                    } else {
                        [action[0], action[1], action[2]]
                    };
                    if takeovers[i].is_none() {
                        frames[i].push(frame_record(env, observation, label));
                    }
                    env.step(executed)?;
                    if let Some(r) = recent.get_mut(i) {
                        r.push(env.render());
                    }
                }
            }
        }
        Ok(envs
            .iter()
            .zip(configs)
            .zip(frames)
            .zip(takeovers)
            .map(|(((env, config), frames), takeover_step)| DaggerEpisode {
                seed: config.seed,
                instruction: env.instruction().to_string(),
                success: env.success(),
                takeover_step,
                frames,
            })
            .collect())
    }
}

/// A frame as recorded: the observation the driver acted on, labeled with the expert's action.
fn frame_record(env: &Env, observation: oflow_sim::Observation, label: [f32; 3]) -> FrameRecord {
    FrameRecord {
        images: vec![observation.image.rgb],
        state: observation.state.to_vec(),
        action: label.to_vec(),
        environment_state: env.environment_state().to_vec(),
    }
}

/// The step at which the expert takes over the episode of `seed`: uniform in
/// `0..step_limit`, from a hash of the seed of its own (not [`expert_turn`]'s draws).
fn takeover_step(seed: u64, step_limit: u32) -> u32 {
    (splitmix(seed ^ 0x7a6b_0c0e_d15c_a11e) % u64::from(step_limit.max(1))) as u32
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Whether the expert's action is executed at this step of the episode: a Bernoulli draw of
/// probability `mix` from a hash of (seed, step), so a collection is reproducible.
fn expert_turn(seed: u64, step: u64, mix: f32) -> bool {
    if mix <= 0.0 {
        return false;
    }
    // SplitMix64 of the pair.
    let z = splitmix(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15).wrapping_add(step));
    ((z >> 40) as f32 / (1u64 << 24) as f32) < mix
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_turns_come_at_the_asked_rate_and_repeat() {
        let draws = |mix| {
            (0..20_000u64)
                .filter(|&s| expert_turn(7 + s / 100, s % 100, mix))
                .count()
        };
        assert_eq!(draws(0.0), 0);
        assert_eq!(draws(1.0), 20_000);
        let quarter = draws(0.25);
        assert!((4_600..5_400).contains(&quarter), "{quarter} of 20000");
        assert_eq!(draws(0.25), quarter);
    }

    #[test]
    fn takeover_steps_cover_the_step_limit_and_repeat() {
        let steps: Vec<u32> = (0..4_000u64).map(|s| takeover_step(s, 80)).collect();
        assert!(steps.iter().all(|&t| t < 80));
        let mut seen = [0usize; 80];
        for &t in &steps {
            seen[t as usize] += 1;
        }
        // 50 expected per step; a uniform draw stays well inside this.
        assert!(seen.iter().all(|&n| (20..90).contains(&n)), "{seen:?}");
        assert_eq!(takeover_step(17, 80), steps[17]);
        assert_eq!(takeover_step(3, 1), 0);
    }
}
