//! A deterministic 2D top-down tabletop simulator for robot-manipulation policies.
//!
//! A planar gripper (a kinematic body driven by velocity actions, with an open/close command)
//! manipulates blocks and balls on a table with real contact dynamics (rapier2d); a software
//! renderer (tiny-skia) draws RGB frames from a top-down camera. Five tasks
//! ([`Task`]) each come with a scripted expert ([`Expert`]) that injects noise to produce
//! diverse demonstrations, a success predicate and a step limit. Evaluation-time
//! perturbations ([`Perturbation`]) follow LIBERO-Plus's seven axes.
//!
//! Same [`EnvConfig`] (task, seed, size, perturbation) ⇒ bit-identical frames, states and
//! expert actions. The simulator knows nothing about datasets or policies; it only steps,
//! renders and judges.
//!
//! # Conventions
//! - World: the table is the unit square, x to the right, y up (metres). The image shows it
//!   top-down with y pointing up the image.
//! - Action `[dx, dy, grip]` in `[-1, 1]^3`: gripper velocity as a fraction of
//!   [`MAX_SPEED`], and `grip > 0` closes the gripper, `grip <= 0` opens it.
//! - State ([`STATE_NAMES`]): gripper position x, y; velocity vx, vy (m/s); gripper opening
//!   (1 open, 0 closed); holding flag (1 while an object is grasped).
//! - Control rate [`CONTROL_HZ`] (recorded as the dataset fps), physics at
//!   [`SUBSTEPS`] substeps per control step. Embodiment id 0.
//!
//! # Example
//!
//! ```
//! use oflow_sim::{Env, EnvConfig, Expert, Task};
//!
//! let config = EnvConfig::new(Task::Reach, 7);
//! let mut env = Env::new(config.clone()).unwrap();
//! let mut expert = Expert::new(&config);
//! while !env.done() {
//!     let action = expert.act(&env);
//!     env.step(action).unwrap();
//! }
//! assert!(env.success());
//! let frame = env.render();
//! assert_eq!((frame.width, frame.height), (112, 112));
//! ```

mod env;
mod expert;
mod perturb;
mod physics;
mod render;
mod scene;
mod task;

pub use env::{Env, EnvConfig, Milestones, Observation, SimError, StepOutcome};
pub use expert::{Expert, Injection};
pub use perturb::{Perturbation, PerturbationKind};
pub use render::Image;
pub use scene::{NamedColor, ObjectState, Privileged};
pub use task::Task;

/// Control steps per second (the dataset fps).
pub const CONTROL_HZ: u32 = 10;
/// Physics substeps per control step.
pub const SUBSTEPS: u32 = 4;
/// Gripper speed at `|dx| = 1` (m/s).
pub const MAX_SPEED: f32 = 0.5;
/// Length of the state vector.
pub const STATE_DIM: usize = 6;
/// Length of the action vector.
pub const ACTION_DIM: usize = 3;
/// Names of the state dimensions, in order.
pub const STATE_NAMES: [&str; STATE_DIM] = ["x", "y", "vx", "vy", "opening", "holding"];
/// Length of the privileged environment-state vector ([`Env::environment_state`]).
pub const ENV_STATE_DIM: usize = 15;
/// Names of the environment-state dimensions, in order (LeRobot's
/// `observation.environment_state`): the gripper (position, velocity, opening, whether it holds
/// the instructed object), the instructed object (position, velocity, whether the task has one
/// still on the table), the goal (reach marker, push or conveyor zone, pick-place bin center;
/// whether the task has one) and the belt speed along x (0 off the conveyor task). Absent
/// quantities are 0 with their flag 0. A diagnostic for a policy's ceiling and for probing
/// encoders: a camera policy never reads it.
pub const ENV_STATE_NAMES: [&str; ENV_STATE_DIM] = [
    "gripper_x",
    "gripper_y",
    "gripper_vx",
    "gripper_vy",
    "gripper_opening",
    "holding_object",
    "object_x",
    "object_y",
    "object_vx",
    "object_vy",
    "object_present",
    "goal_x",
    "goal_y",
    "goal_present",
    "belt_speed",
];
/// Names of the action dimensions, in order.
pub const ACTION_NAMES: [&str; ACTION_DIM] = ["dx", "dy", "grip"];
/// Default rendered image side (an 8×8 grid of 14-pixel patches).
pub const DEFAULT_IMAGE_SIZE: u32 = 112;
/// The embodiment id of the simulated gripper.
pub const EMBODIMENT_ID: u32 = 0;
/// The name of the single camera (`observation.images.top` in datasets).
pub const CAMERA_NAME: &str = "top";
