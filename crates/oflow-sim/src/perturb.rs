//! Evaluation-time perturbations modeled on LIBERO-Plus's seven axes.
//!
//! Each perturbation has a strength (0 = none, 1 = the documented full range; larger values
//! extrapolate). Its random parameters come from their own RNG stream, so a perturbed episode
//! has the same underlying scene as the unperturbed episode of the same seed, and only the
//! perturbed axis differs.

use std::fmt;
use std::str::FromStr;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::env::SimError;
use crate::scene::SceneSpec;
use crate::task::Task;

/// The seven perturbation axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PerturbationKind {
    /// Shift (±0.08 of the view), rotate (±12°) and zoom (±15 %) the camera.
    Camera,
    /// Random initial gripper position over the table and a partly closed gripper.
    Robot,
    /// Paraphrased instructions and distractor words.
    Language,
    /// Brightness (−45 %…+35 %) and per-channel color gain (±20 %).
    Light,
    /// Another table color and a checker or stripe texture.
    Background,
    /// Gaussian pixel noise (σ up to 20/255) and a blur from strength 0.5.
    Noise,
    /// Visual-only distractor objects and shifted object positions (±0.08 m).
    Layout,
}

impl PerturbationKind {
    /// Every axis, in LIBERO-Plus order.
    pub const ALL: [PerturbationKind; 7] = [
        PerturbationKind::Camera,
        PerturbationKind::Robot,
        PerturbationKind::Language,
        PerturbationKind::Light,
        PerturbationKind::Background,
        PerturbationKind::Noise,
        PerturbationKind::Layout,
    ];

    /// Command-line name.
    pub fn name(&self) -> &'static str {
        match self {
            PerturbationKind::Camera => "camera",
            PerturbationKind::Robot => "robot",
            PerturbationKind::Language => "language",
            PerturbationKind::Light => "light",
            PerturbationKind::Background => "background",
            PerturbationKind::Noise => "noise",
            PerturbationKind::Layout => "layout",
        }
    }
}

impl fmt::Display for PerturbationKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for PerturbationKind {
    type Err = SimError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        PerturbationKind::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| SimError::UnknownPerturbation(s.to_string()))
    }
}

/// A perturbation axis with a strength.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Perturbation {
    /// Which axis.
    pub kind: PerturbationKind,
    /// 0 = none, 1 = the documented full range.
    pub strength: f32,
}

impl Perturbation {
    /// A perturbation at the given strength.
    pub fn new(kind: PerturbationKind, strength: f32) -> Self {
        Self { kind, strength }
    }
}

/// Table surface pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Texture {
    Plain,
    /// Checkerboard with `cell` metres and brightness amplitude `amp` (0..1).
    Checker {
        cell: f32,
        amp: f32,
    },
    /// Stripes along `angle` with `period` metres.
    Stripes {
        period: f32,
        amp: f32,
        angle: f32,
    },
}

/// Everything the renderer varies: camera, light, table, sensor noise.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ViewParams {
    /// Camera shift as a fraction of the view.
    pub shift: [f32; 2],
    /// Camera roll (radians).
    pub rotation: f32,
    /// Zoom factor (>1 zooms in).
    pub zoom: f32,
    pub brightness: f32,
    pub gain: [f32; 3],
    pub table_rgb: [u8; 3],
    pub texture: Texture,
    /// Gaussian noise σ in 0..255 units.
    pub noise_sigma: f32,
    pub blur: bool,
}

impl Default for ViewParams {
    fn default() -> Self {
        Self {
            shift: [0.0, 0.0],
            rotation: 0.0,
            zoom: 1.0,
            brightness: 1.0,
            gain: [1.0; 3],
            table_rgb: [205, 190, 165],
            texture: Texture::Plain,
            noise_sigma: 0.0,
            blur: false,
        }
    }
}

fn sym(rng: &mut ChaCha8Rng) -> f32 {
    rng.random_range(-1.0f32..1.0)
}

/// Sample the view parameters of a visual perturbation.
pub(crate) fn sample_view(p: Option<Perturbation>, rng: &mut ChaCha8Rng) -> ViewParams {
    let mut view = ViewParams::default();
    let Some(p) = p else { return view };
    let s = p.strength;
    match p.kind {
        PerturbationKind::Camera => {
            // Never an identity transform at s > 0: each component has a floor of 30 %.
            let signed = |rng: &mut ChaCha8Rng| {
                let m = rng.random_range(0.3f32..1.0);
                if rng.random_bool(0.5) { m } else { -m }
            };
            view.shift = [signed(rng) * 0.08 * s, signed(rng) * 0.08 * s];
            view.rotation = signed(rng) * 12f32.to_radians() * s;
            view.zoom = 1.0 + signed(rng) * 0.15 * s;
        }
        PerturbationKind::Light => {
            let m = rng.random_range(0.4f32..1.0);
            view.brightness = if rng.random_bool(0.5) {
                1.0 - 0.45 * s * m
            } else {
                1.0 + 0.35 * s * m
            };
            for g in &mut view.gain {
                *g = 1.0 + sym(rng) * 0.2 * s;
            }
        }
        PerturbationKind::Background => {
            const TABLES: [[u8; 3]; 5] = [
                [120, 140, 160],
                [90, 110, 80],
                [170, 120, 110],
                [230, 230, 225],
                [140, 120, 150],
            ];
            let base = view.table_rgb;
            let other = TABLES[rng.random_range(0..TABLES.len())];
            let mix = s.min(1.0);
            view.table_rgb = std::array::from_fn(|c| {
                (base[c] as f32 * (1.0 - mix) + other[c] as f32 * mix) as u8
            });
            let amp = (0.25 * s).min(0.5);
            view.texture = if rng.random_bool(0.5) {
                Texture::Checker {
                    cell: rng.random_range(0.05..0.12),
                    amp,
                }
            } else {
                Texture::Stripes {
                    period: rng.random_range(0.04..0.1),
                    amp,
                    angle: rng.random_range(0.0..std::f32::consts::PI),
                }
            };
        }
        PerturbationKind::Noise => {
            view.noise_sigma = 20.0 * s;
            view.blur = s >= 0.5;
        }
        PerturbationKind::Robot | PerturbationKind::Language | PerturbationKind::Layout => {}
    }
    view
}

/// Robot perturbation: move the initial gripper toward a uniform random position and leave
/// it partly closed (never below the pushing threshold, so it starts hovering).
pub(crate) fn perturb_robot(scene: &mut SceneSpec, strength: f32, rng: &mut ChaCha8Rng) {
    let s = strength.min(1.0);
    let random = [rng.random_range(0.1..0.9), rng.random_range(0.1..0.9)];
    let start = scene.gripper_start;
    scene.gripper_start = [
        start[0] + (random[0] - start[0]) * s,
        start[1] + (random[1] - start[1]) * s,
    ];
    scene.gripper_opening = 1.0 - 0.45 * s * rng.random_range(0.5f32..1.0);
}

fn templates(task: Task) -> &'static [&'static str] {
    match task {
        Task::Reach => &[
            "reach the {o} marker",
            "move the gripper to the {o} marker",
            "go to the {o} dot",
            "touch the {o} target with the gripper",
        ],
        Task::Push => &[
            "push the {o} block into the {z} zone",
            "slide the {o} cube onto the {z} area",
            "move the {o} block to the {z} region by pushing it",
            "shove the {o} block until it is inside the {z} square",
        ],
        Task::PickPlace => &[
            "pick up the {o} block and place it in the bin",
            "put the {o} cube into the container",
            "grasp the {o} block and drop it in the box",
            "move the {o} block into the bin",
        ],
        Task::ConveyorPick => &[
            "pick the {o} block from the conveyor and place it on the {z} zone",
            "grab the {o} cube off the moving belt and put it on the {z} area",
            "take the {o} block from the belt and set it down on the {z} region",
            "catch the {o} block on the conveyor and bring it to the {z} zone",
        ],
        Task::Handover => &[
            "catch the {o} ball and hold it still",
            "grab the incoming {o} ball and keep it steady",
            "intercept the {o} ball and hold it without moving",
            "take the {o} ball as it comes and hold on to it",
        ],
    }
}

const FILLERS_BEFORE: [&str; 4] = ["please", "now", "robot,", "okay,"];
const FILLERS_AFTER: [&str; 4] = ["carefully", "right away", "if you can", "for me"];

/// Language perturbation: paraphrase with probability `strength` and add distractor words;
/// the meaning (object, goal) is unchanged, and at strength > 0 the text always differs.
pub(crate) fn perturb_instruction(
    scene: &SceneSpec,
    strength: f32,
    rng: &mut ChaCha8Rng,
) -> String {
    let (object, zone) = scene.instruction_slots();
    let all = templates(scene.task);
    let template = if rng.random_bool(strength.clamp(0.0, 1.0) as f64) {
        all[rng.random_range(1..all.len())]
    } else {
        all[0]
    };
    let mut text = template.replace("{o}", &object).replace("{z}", &zone);
    let fillers = (2.0 * strength).round() as usize;
    for k in 0..fillers {
        if k % 2 == 0 {
            let w = FILLERS_BEFORE[rng.random_range(0..FILLERS_BEFORE.len())];
            text = format!("{w} {text}");
        } else {
            let w = FILLERS_AFTER[rng.random_range(0..FILLERS_AFTER.len())];
            text = format!("{text} {w}");
        }
    }
    if strength > 0.0 && text == scene.instruction() {
        text = format!("please {text}");
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_refused() {
        for p in PerturbationKind::ALL {
            assert_eq!(p.name().parse::<PerturbationKind>().unwrap(), p);
        }
        let err = "fog".parse::<PerturbationKind>().unwrap_err().to_string();
        assert!(err.contains("'fog'") && err.contains("background"), "{err}");
    }
}
