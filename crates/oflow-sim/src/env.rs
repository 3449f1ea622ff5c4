//! The environment: reset from a config, step with an action, observe, judge success.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::perturb::{
    Perturbation, PerturbationKind, ViewParams, perturb_instruction, perturb_robot, sample_view,
};
use crate::physics::Physics;
use crate::render::{Frame, Image, render, render_target_mask};
use crate::scene::{ObjectState, Privileged, SceneSpec, dist, perturb_layout, sample_scene};
use crate::task::Task;
use crate::{DEFAULT_IMAGE_SIZE, ENV_STATE_DIM, STATE_DIM};

/// Simulator errors.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// No task has this name.
    #[error("unknown task '{0}': expected one of reach, push, pick-place, conveyor-pick, handover")]
    UnknownTask(String),
    /// No perturbation has this name.
    #[error(
        "unknown perturbation '{0}': expected one of camera, robot, language, light, background, noise, layout"
    )]
    UnknownPerturbation(String),
    /// Image side outside the supported range.
    #[error("image size {0} is out of range: expected 16..=1024 pixels")]
    BadImageSize(u32),
    /// Perturbation strength negative or not finite.
    #[error("perturbation strength {0} is invalid: expected a finite value >= 0")]
    BadStrength(f32),
    /// An action component is NaN or infinite.
    #[error("action {0:?} has a non-finite component")]
    NonFiniteAction([f32; 3]),
    /// `step` after the episode ended.
    #[error("the episode is over (success or step limit); reset with a new Env")]
    EpisodeOver,
}

/// What defines an episode: same config ⇒ bit-identical episode.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvConfig {
    /// The task.
    pub task: Task,
    /// Episode seed: scene layout, perturbation parameters, expert noise and sensor noise all
    /// derive from it through separate streams.
    pub seed: u64,
    /// Rendered image side in pixels (default 112).
    pub image_size: u32,
    /// Optional evaluation-time perturbation.
    pub perturbation: Option<Perturbation>,
}

impl EnvConfig {
    /// Unperturbed episode of `task` at the default image size.
    pub fn new(task: Task, seed: u64) -> Self {
        Self {
            task,
            seed,
            image_size: DEFAULT_IMAGE_SIZE,
            perturbation: None,
        }
    }

    /// The same episode under a perturbation.
    pub fn with_perturbation(mut self, perturbation: Perturbation) -> Self {
        self.perturbation = Some(perturbation);
        self
    }

    /// The same episode rendered at another size.
    pub fn with_image_size(mut self, size: u32) -> Self {
        self.image_size = size;
        self
    }
}

/// An observation as a policy sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The top camera frame.
    pub image: Image,
    /// The state vector (see [`crate::STATE_NAMES`]).
    pub state: [f32; STATE_DIM],
    /// The language instruction.
    pub instruction: String,
}

/// Result of one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StepOutcome {
    /// The success predicate holds now.
    pub success: bool,
    /// The episode ended (success, step limit, or the object was lost).
    pub done: bool,
}

/// Independent, reproducible RNG streams from one episode seed.
pub(crate) fn stream(seed: u64, stream: u64) -> ChaCha8Rng {
    // splitmix64 of the pair, so nearby seeds give unrelated streams.
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

pub(crate) const STREAM_SCENE: u64 = 1;
pub(crate) const STREAM_PERTURBATION: u64 = 2;
pub(crate) const STREAM_EXPERT: u64 = 3;
const STREAM_SENSOR: u64 = 4;
pub(crate) const STREAM_INJECTION: u64 = 5;

/// Consecutive still steps while holding that count as a successful handover.
const HANDOVER_STILL_STEPS: u32 = 5;

/// What an episode reached on the way, whether or not it succeeded: the record that tells
/// one failure from another (a grasp never made, a held ball never stilled, a block pushed
/// off the table). Updated at every [`Env::step`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Milestones {
    /// The task's object was held at the end of some step (grasping tasks; `push` and
    /// `reach` never hold it).
    pub target_held: bool,
    /// The longest run of consecutive steps that ended holding the object below the
    /// handover's speed limit (`handover` succeeds at 5).
    pub longest_still_hold: u32,
    /// The task's object left the table (fell off, or off a belt's end).
    pub target_lost: bool,
    /// Closings of the gripper that tried to grasp (an opening crossing the grasp opening).
    pub grasp_attempts: u32,
    /// The smallest distance (m) between the gripper and the task's object at any of those
    /// closings (a grasp needs at most 0.045); `None` without an attempt or an object.
    pub closest_grasp: Option<f32>,
    /// The smallest distance (m) reached between what the predicate measures and the goal's
    /// centre: the gripper and the named marker in `reach`, the object and its zone or bin
    /// elsewhere; `None` in `handover`, which has no goal region.
    pub closest_to_goal: Option<f32>,
    /// The same distance at the episode's start: with `closest_to_goal` it tells an object
    /// never brought closer from one pushed part of the way.
    pub start_to_goal: Option<f32>,
}

/// One episode of one task.
pub struct Env {
    config: EnvConfig,
    scene: SceneSpec,
    physics: Physics,
    view: ViewParams,
    instruction: String,
    step: u32,
    success: bool,
    still_steps: u32,
    milestones: Milestones,
}

impl Env {
    /// Reset an episode.
    pub fn new(config: EnvConfig) -> Result<Self, SimError> {
        if !(16..=1024).contains(&config.image_size) {
            return Err(SimError::BadImageSize(config.image_size));
        }
        if let Some(p) = config.perturbation
            && (!p.strength.is_finite() || p.strength < 0.0)
        {
            return Err(SimError::BadStrength(p.strength));
        }
        let mut scene = sample_scene(config.task, &mut stream(config.seed, STREAM_SCENE));
        let mut rng = stream(config.seed, STREAM_PERTURBATION);
        let mut instruction = scene.instruction();
        match config.perturbation {
            Some(p) if p.kind == PerturbationKind::Layout => {
                perturb_layout(&mut scene, p.strength, &mut rng)
            }
            Some(p) if p.kind == PerturbationKind::Robot => {
                perturb_robot(&mut scene, p.strength, &mut rng)
            }
            Some(p) if p.kind == PerturbationKind::Language => {
                instruction = perturb_instruction(&scene, p.strength, &mut rng)
            }
            _ => {}
        }
        let view = sample_view(config.perturbation, &mut rng);
        let physics = Physics::new(&scene);
        let mut env = Self {
            config,
            scene,
            physics,
            view,
            instruction,
            step: 0,
            success: false,
            still_steps: 0,
            milestones: Milestones::default(),
        };
        env.milestones.start_to_goal = env.goal_distance();
        Ok(env)
    }

    /// What this episode has reached so far (see [`Milestones`]).
    pub fn milestones(&self) -> Milestones {
        self.milestones
    }

    /// The config this episode was reset from.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.config.task
    }

    /// The instruction, after any language perturbation.
    pub fn instruction(&self) -> &str {
        &self.instruction
    }

    /// Control steps taken.
    pub fn step_count(&self) -> u32 {
        self.step
    }

    /// Whether the success predicate held at the last step.
    pub fn success(&self) -> bool {
        self.success
    }

    /// Whether the episode has ended.
    pub fn done(&self) -> bool {
        self.success || self.step >= self.config.task.step_limit() || self.target_lost()
    }

    fn target_lost(&self) -> bool {
        self.scene
            .target_object
            .is_some_and(|i| self.physics.is_removed(i))
    }

    /// The state vector: x, y, vx, vy, opening, holding.
    pub fn state(&self) -> [f32; STATE_DIM] {
        let p = self.physics.gripper_pos;
        let v = self.physics.gripper_vel;
        [
            p.x,
            p.y,
            v.x,
            v.y,
            self.physics.opening,
            if self.physics.held().is_some() {
                1.0
            } else {
                0.0
            },
        ]
    }

    /// Render the current frame.
    pub fn render(&self) -> Image {
        render(&self.frame(), self.config.image_size)
    }

    /// What the renderer draws of the current state.
    fn frame(&self) -> Frame<'_> {
        let objects = (0..self.physics.object_count())
            .map(|i| {
                let p = self.physics.object_pos(i);
                let v = self.physics.object_vel(i);
                ([p.x, p.y], [v.x, v.y], !self.physics.is_removed(i))
            })
            .collect();
        let p = self.physics.gripper_pos;
        Frame {
            scene: &self.scene,
            view: &self.view,
            gripper_pos: [p.x, p.y],
            opening: self.physics.opening,
            objects,
            belt_travel: self.physics.belt_travel,
            noise_seed: {
                use rand::RngCore;
                // One stream per (seed, step): distinct for every pair.
                stream(self.config.seed, STREAM_SENSOR + 16 * u64::from(self.step)).next_u64()
            },
        }
    }

    /// Which pixels of [`Self::render`]'s frame show the task's target: the named object (the
    /// manipulated block or ball), or in `reach` the named marker. Row-major, one entry per
    /// pixel of the `image_size`×`image_size` frame: the shape where it covers at least half
    /// a pixel, without its motion streak, less what the gripper hides. For measuring what
    /// an encoder's patches separate (object masks), not for policies.
    pub fn target_mask(&self) -> Vec<bool> {
        render_target_mask(&self.frame(), self.config.image_size)
    }

    /// Image, state and instruction.
    pub fn observation(&self) -> Observation {
        Observation {
            image: self.render(),
            state: self.state(),
            instruction: self.instruction.clone(),
        }
    }

    /// The privileged state scripted experts read.
    pub fn privileged(&self) -> Privileged {
        let held = self.physics.held();
        let objects = (0..self.physics.object_count())
            .map(|i| {
                let p = self.physics.object_pos(i);
                let v = self.physics.object_vel(i);
                ObjectState {
                    pos: [p.x, p.y],
                    vel: [v.x, v.y],
                    held: held == Some(i),
                    removed: self.physics.is_removed(i),
                }
            })
            .collect();
        let goal = self.goal_center();
        let p = self.physics.gripper_pos;
        let v = self.physics.gripper_vel;
        Privileged {
            gripper_pos: [p.x, p.y],
            gripper_vel: [v.x, v.y],
            opening: self.physics.opening,
            held,
            objects,
            target_object: self.scene.target_object,
            goal,
            belt_speed: self.scene.belt.map(|b| b.speed),
            step: self.step,
        }
    }

    /// The privileged scene state as one vector in [`crate::ENV_STATE_NAMES`] order, the
    /// same length for every task (recorded as `observation.environment_state`).
    pub fn environment_state(&self) -> [f32; ENV_STATE_DIM] {
        let p = self.privileged();
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let object = p.target_object.map(|i| p.objects[i]).filter(|o| !o.removed);
        let [ox, oy] = object.map_or([0.0; 2], |o| o.pos);
        let [ovx, ovy] = object.map_or([0.0; 2], |o| o.vel);
        let [gx, gy] = p.goal.unwrap_or([0.0; 2]);
        [
            p.gripper_pos[0],
            p.gripper_pos[1],
            p.gripper_vel[0],
            p.gripper_vel[1],
            p.opening,
            flag(p.held.is_some() && p.held == p.target_object),
            ox,
            oy,
            ovx,
            ovy,
            flag(object.is_some()),
            gx,
            gy,
            flag(p.goal.is_some()),
            p.belt_speed.unwrap_or(0.0),
        ]
    }

    /// Apply one action (clamped to [-1, 1]) for one control step.
    pub fn step(&mut self, action: [f32; 3]) -> Result<StepOutcome, SimError> {
        if self.done() {
            return Err(SimError::EpisodeOver);
        }
        if action.iter().any(|a| !a.is_finite()) {
            return Err(SimError::NonFiniteAction(action));
        }
        self.physics.step(action.map(|a| a.clamp(-1.0, 1.0)));
        self.step += 1;
        self.success = self.evaluate_success();
        self.update_milestones();
        Ok(StepOutcome {
            success: self.success,
            done: self.done(),
        })
    }

    fn update_milestones(&mut self) {
        let target = self.scene.target_object;
        let lost = self.target_lost();
        let to_goal = self.goal_distance();
        let m = &mut self.milestones;
        m.target_held |= target.is_some() && self.physics.held() == target;
        m.longest_still_hold = m.longest_still_hold.max(self.still_steps);
        m.target_lost |= lost;
        if let Some(distances) = &self.physics.last_grasp_attempt {
            m.grasp_attempts += 1;
            if let Some(&d) = target.and_then(|i| distances.get(i)) {
                m.closest_grasp = Some(m.closest_grasp.map_or(d, |c| c.min(d)));
            }
        }
        if let Some(d) = to_goal {
            m.closest_to_goal = Some(m.closest_to_goal.map_or(d, |c| c.min(d)));
        }
    }

    /// The distance (m) between what the task's predicate measures (the gripper in `reach`,
    /// the object elsewhere, while it is on the table) and its goal's centre.
    fn goal_distance(&self) -> Option<f32> {
        let target = self.scene.target_object;
        let measured = match self.config.task {
            Task::Reach => Some([self.physics.gripper_pos.x, self.physics.gripper_pos.y]),
            _ => target
                .filter(|&i| !self.physics.is_removed(i))
                .map(|i| self.physics.object_pos(i))
                .map(|p| [p.x, p.y]),
        };
        Some(dist(measured?, self.goal_center()?))
    }

    /// The centre of the task's goal: the named marker, zone or bin (`handover` has none).
    fn goal_center(&self) -> Option<[f32; 2]> {
        match self.config.task {
            Task::Reach => self.scene.target_marker.map(|i| self.scene.markers[i].1),
            Task::Push | Task::ConveyorPick => {
                self.scene.target_zone.map(|i| self.scene.zones[i].center)
            }
            Task::PickPlace => self.scene.bin.map(|b| b.center),
            Task::Handover => None,
        }
    }

    fn evaluate_success(&mut self) -> bool {
        let gripper = [self.physics.gripper_pos.x, self.physics.gripper_pos.y];
        let target = self.scene.target_object;
        let target_pos = target.map(|i| {
            let p = self.physics.object_pos(i);
            [p.x, p.y]
        });
        let free =
            target.is_some_and(|i| self.physics.held() != Some(i) && !self.physics.is_removed(i));
        match self.config.task {
            Task::Reach => self
                .scene
                .target_marker
                .is_some_and(|i| dist(gripper, self.scene.markers[i].1) < 0.04),
            Task::Push => match (self.scene.target_zone, target_pos) {
                (Some(z), Some(p)) => self.scene.zones[z].contains(p, 0.01),
                _ => false,
            },
            Task::PickPlace => match (self.scene.bin, target_pos) {
                (Some(bin), Some(p)) => free && bin.contains(p, 0.02),
                _ => false,
            },
            Task::ConveyorPick => match (self.scene.target_zone, target_pos) {
                (Some(z), Some(p)) => free && self.scene.zones[z].contains(p, 0.01),
                _ => false,
            },
            Task::Handover => {
                let holding = target.is_some() && self.physics.held() == target;
                if holding && self.physics.gripper_vel.length() < 0.01 {
                    self.still_steps += 1;
                } else {
                    self.still_steps = 0;
                }
                self.still_steps >= HANDOVER_STILL_STEPS
            }
        }
    }
}
