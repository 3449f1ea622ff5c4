//! What a policy is made of, as stored in `oflow.config` of `policy.safetensors`: the variant,
//! the action-head architecture, the factorizer, the VL stand-in or GR00T N1.5's backbone,
//! the encoder, the frozen
//! foresight model's architecture and rollout, and the robot's state and action widths.
//! Also the min-max normalization of states and actions.

use oflow_action_expert::{ActionHeadConfig, ObjectBranchConfig};
use oflow_encoder::EncoderSpec;
use oflow_factorization::FactorizerConfig;
use oflow_foresight::{ForesightConfig, RolloutConfig};
use oflow_vl::{GrootBackboneSpec, StandInConfig};
use serde::{Deserialize, Serialize};

use crate::PolicyError;

/// Which object tokens the action expert attends to (the paper's ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    /// Full OFlow: hierarchical prototypes of the M predicted frames.
    #[default]
    Oflow,
    /// Prototypes of the current frame instead of predicted frames.
    NoForesight,
    /// Every predicted patch token (optionally pooled) instead of prototypes.
    NoOa,
    /// No object branch: the plain GR00T-style head (the stand-in for a pretrained VLA).
    Plain,
}

impl Variant {
    /// All variants in report order.
    pub const ALL: [Variant; 4] = [
        Variant::Oflow,
        Variant::NoForesight,
        Variant::NoOa,
        Variant::Plain,
    ];

    /// The name used in configs, reports and `results.json`.
    pub fn name(&self) -> &'static str {
        match self {
            Variant::Oflow => "oflow",
            Variant::NoForesight => "no-foresight",
            Variant::NoOa => "no-oa",
            Variant::Plain => "plain",
        }
    }

    /// Whether the variant rolls out the foresight model.
    pub fn uses_foresight(&self) -> bool {
        matches!(self, Variant::Oflow | Variant::NoOa)
    }
}

impl std::str::FromStr for Variant {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Variant::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .ok_or_else(|| {
                PolicyError::Config(format!(
                    "unknown variant '{s}': expected oflow, no-foresight, no-oa or plain"
                ))
            })
    }
}

/// What the action expert observes besides the instruction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ObservationSource {
    /// The camera (through the encoder) and the robot state (`observation.state`): a real
    /// policy.
    #[default]
    Camera,
    /// The privileged scene state (`observation.environment_state`) as the state input, with
    /// the image tokens masked out: a diagnostic ceiling of what the head and the training
    /// recipe can do, never reported as a camera policy. `plain` only.
    EnvironmentState,
}

impl ObservationSource {
    /// Every source.
    pub const ALL: [ObservationSource; 2] = [
        ObservationSource::Camera,
        ObservationSource::EnvironmentState,
    ];

    /// The dataset feature the state input comes from.
    pub fn state_key(&self) -> &'static str {
        match self {
            ObservationSource::Camera => "observation.state",
            ObservationSource::EnvironmentState => "observation.environment_state",
        }
    }

    /// The name used in configs and reports.
    pub fn name(&self) -> &'static str {
        match self {
            ObservationSource::Camera => "camera",
            ObservationSource::EnvironmentState => "environment-state",
        }
    }
}

impl std::str::FromStr for ObservationSource {
    type Err = PolicyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ObservationSource::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                PolicyError::Config(format!(
                    "unknown observation '{s}': expected camera or environment-state"
                ))
            })
    }
}

/// The frozen stage-I model a policy rolls out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForesightSpec {
    /// Architecture.
    pub model: ForesightConfig,
    /// M frames, T steps.
    pub rollout: RolloutConfig,
    /// Per-channel latent mean it was trained with.
    pub mean: Vec<f32>,
    /// Per-channel latent std it was trained with.
    pub std: Vec<f32>,
    /// **\[ours\]** Frames the rollout is conditioned on: the current one and `history - 1`
    /// earlier ones, `history_stride` control steps apart. 1 (the default) is the paper's
    /// "conditioned on the current observation"; one frame cannot show motion (a belt's
    /// speed, a ball's velocity), so the predicted frames can only guess it.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub history: usize,
    /// Control steps between history frames: the stride stage I was trained at (0 when
    /// `history` is 1).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub history_stride: usize,
}

fn one() -> usize {
    1
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

/// Everything needed to rebuild a policy's modules (weights aside).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySpec {
    /// Which object tokens.
    pub variant: Variant,
    /// The action expert; its `objects` branch must fit the variant ([`PolicySpec::validate`]).
    pub head: ActionHeadConfig,
    /// Granularity levels of the prototypes (oflow, no-foresight).
    pub factorizer: FactorizerConfig,
    /// `no-oa`: average-pool predicted patch tokens over `patch_pool × patch_pool` patches.
    pub patch_pool: usize,
    /// The frozen VL stand-in. With [`PolicySpec::backbone`] only its `encoder_dim` (the
    /// latent width the object tokens have) and `width` (= `head.backbone_embedding_dim`)
    /// are read.
    pub vl: StandInConfig,
    /// The image encoder (DINOv2 weights referenced by path; their hash is in the identity).
    pub encoder: EncoderSpec,
    /// Patch grid of the encoder at the training image size.
    pub grid: [usize; 2],
    /// The frozen foresight model (absent for `plain`).
    pub foresight: Option<ForesightSpec>,
    /// Real state values per observation (padded to `head.max_state_dim`).
    pub state_dim: usize,
    /// The state entries the action expert sees, in order (default: all). Observations still
    /// carry all `state_dim` values; e.g. `[0, 1, 4, 5]` hides the simulator's velocities.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state_indices: Option<Vec<usize>>,
    /// Real action values per step (padded to `head.action_dim`).
    pub action_dim: usize,
    /// Embodiment slot of the category-specific layers.
    pub embodiment: usize,
    /// Camera (default) or the privileged scene state (a diagnostic; see
    /// [`ObservationSource`]). Files written before this field existed are camera policies.
    #[serde(default, skip_serializing_if = "is_camera")]
    pub observation: ObservationSource,
    /// **\[ours\]** Width of the place code appended to every object token (0: the paper's
    /// prototypes alone; a multiple of 4). A prototype is a mean of patch features and says
    /// what a region looks like, not where it is; with this each token also carries
    /// [`oflow_nn::embedding::place_code`] of its place (a cluster's mean patch, a pooled
    /// cell's centre), so the predicted frames' tokens can say where the objects will be.
    /// `plain` has no object tokens and ignores it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub object_place_dim: usize,
    /// GR00T N1.5's Eagle backbone for ψ instead of the stand-in: the current camera image
    /// and the instruction through the checkpoint's SigLIP, connector and cut Qwen3, its
    /// `backbone_features` [T, project_to_dim] as the VL tokens. Named by its two folders and
    /// pinned by the SHA-256 of every file they hold that the features depend on; absent
    /// (the default) for the stand-in.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone: Option<GrootBackboneSpec>,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_camera(o: &ObservationSource) -> bool {
    *o == ObservationSource::Camera
}

impl PolicySpec {
    /// An `oflow` spec for a policy built from random weights (benchmarks, backend parity
    /// tests): the given head, foresight model and rollout, the default factorizer, the VL
    /// stand-in at the head's width with `vl_pool` image tokens per side, identity latent
    /// statistics, a 6-D state and 3-D actions, and the head's object branch set to match.
    pub fn random_oflow(
        head: ActionHeadConfig,
        foresight: ForesightConfig,
        rollout: RolloutConfig,
        encoder: EncoderSpec,
        vl_pool: usize,
    ) -> Self {
        let c = foresight.latent_dim;
        let mut spec = Self {
            variant: Variant::Oflow,
            vl: StandInConfig {
                width: head.backbone_embedding_dim,
                encoder_dim: c,
                pool: vl_pool,
                ..Default::default()
            },
            head,
            factorizer: FactorizerConfig::default(),
            patch_pool: 1,
            encoder,
            grid: foresight.grid,
            foresight: Some(ForesightSpec {
                model: foresight,
                rollout,
                mean: vec![0.0; c],
                std: vec![1.0; c],
                history: 1,
                history_stride: 0,
            }),
            state_dim: 6,
            state_indices: None,
            action_dim: 3,
            embodiment: 0,
            observation: Default::default(),
            object_place_dim: 0,
            backbone: None,
        };
        spec.head.objects = spec.object_branch();
        spec
    }

    /// Camera frames one inference reads: the current one plus the foresight's history
    /// (1 unless the variant rolls out a foresight model conditioned on several frames).
    pub fn history_frames(&self) -> usize {
        match &self.foresight {
            Some(f) if self.variant.uses_foresight() => f.history,
            _ => 1,
        }
    }

    /// Control steps between consecutive frames of [`history_frames`](Self::history_frames)
    /// (0 when it is 1).
    pub fn history_stride(&self) -> usize {
        if self.history_frames() > 1 {
            self.foresight.as_ref().map_or(0, |f| f.history_stride)
        } else {
            0
        }
    }

    /// The object branch the head needs for this variant.
    pub fn object_branch(&self) -> Option<ObjectBranchConfig> {
        let latent_dim = self.vl.encoder_dim + self.object_place_dim;
        let frames = self.foresight.as_ref().map_or(1, |f| f.rollout.frames);
        match self.variant {
            Variant::Plain => None,
            Variant::Oflow => Some(ObjectBranchConfig {
                latent_dim,
                frames,
                levels: self.factorizer.levels.len(),
            }),
            Variant::NoForesight => Some(ObjectBranchConfig {
                latent_dim,
                frames: 1,
                levels: self.factorizer.levels.len(),
            }),
            Variant::NoOa => Some(ObjectBranchConfig {
                latent_dim,
                frames,
                levels: 1,
            }),
        }
    }

    /// Check that the parts fit together; names the offending field.
    pub fn validate(&self) -> Result<(), PolicyError> {
        let bad = |m: String| Err(PolicyError::Config(m));
        self.head.validate()?;
        if self.observation == ObservationSource::EnvironmentState && self.variant != Variant::Plain
        {
            return bad(format!(
                "observation = \"environment-state\" is the privileged diagnostic of the plain head; \
                 variant '{}' attends to object tokens of camera latents (use variant = \"plain\")",
                self.variant.name()
            ));
        }
        if self.backbone.is_some() && self.observation != ObservationSource::Camera {
            return bad(
                "backbone: GR00T's backbone reads the camera; observation = \"environment-state\" \
                 (the privileged diagnostic) uses the stand-in"
                    .into(),
            );
        }
        if self.head.objects != self.object_branch() {
            return bad(format!(
                "head.objects is {:?} but variant '{}' needs {:?}",
                self.head.objects,
                self.variant.name(),
                self.object_branch()
            ));
        }
        if self.vl.width != self.head.backbone_embedding_dim {
            return bad(format!(
                "vl.width = {} must equal head.backbone_embedding_dim = {}",
                self.vl.width, self.head.backbone_embedding_dim
            ));
        }
        if self.state_dim == 0 || self.state_dim > self.head.max_state_dim {
            return bad(format!(
                "state_dim = {} must be in 1..={} (head.max_state_dim)",
                self.state_dim, self.head.max_state_dim
            ));
        }
        if let Some(indices) = &self.state_indices
            && (indices.is_empty()
                || indices.len() > self.head.max_state_dim
                || indices.iter().any(|&i| i >= self.state_dim))
        {
            return bad(format!(
                "state_indices = {indices:?} must pick 1..={} of the {} state entries",
                self.head.max_state_dim, self.state_dim
            ));
        }
        if self.action_dim == 0 || self.action_dim > self.head.action_dim {
            return bad(format!(
                "action_dim = {} must be in 1..={} (head.action_dim)",
                self.action_dim, self.head.action_dim
            ));
        }
        if self.embodiment >= self.head.max_num_embodiments {
            return bad(format!(
                "embodiment = {} must be below head.max_num_embodiments = {}",
                self.embodiment, self.head.max_num_embodiments
            ));
        }
        if !self.object_place_dim.is_multiple_of(4) {
            return bad(format!(
                "object_place_dim = {} must be a multiple of 4 (a sine and a cosine per axis and frequency)",
                self.object_place_dim
            ));
        }
        if self.patch_pool == 0
            || !self.grid[0].is_multiple_of(self.patch_pool)
            || !self.grid[1].is_multiple_of(self.patch_pool)
        {
            return bad(format!(
                "patch_pool = {} must divide the patch grid {:?}",
                self.patch_pool, self.grid
            ));
        }
        match (&self.foresight, self.variant.uses_foresight()) {
            (None, _) if self.variant != Variant::Plain => {
                return bad(format!(
                    "variant '{}' needs a foresight model",
                    self.variant.name()
                ));
            }
            (Some(f), _) if f.model.latent_dim != self.vl.encoder_dim => {
                return bad(format!(
                    "the foresight model's latent_dim = {} differs from vl.encoder_dim = {}",
                    f.model.latent_dim, self.vl.encoder_dim
                ));
            }
            (Some(f), _) if f.history == 0 || (f.history > 1 && f.history_stride == 0) => {
                return bad(format!(
                    "foresight.history = {} with history_stride = {}: the history needs at least the current frame, and earlier frames a stride of at least 1 control step",
                    f.history, f.history_stride
                ));
            }
            (Some(f), _) if f.model.grid != self.grid => {
                return bad(format!(
                    "the foresight model's grid {:?} differs from the encoder grid {:?}",
                    f.model.grid, self.grid
                ));
            }
            _ => {}
        }
        Ok(())
    }
}

impl PolicySpec {
    /// Append what the action expert sees of one raw state: the selected entries, normalized,
    /// zero-padded to `head.max_state_dim`. The trainer and the policy both call this.
    pub fn push_model_state(&self, stats: &MinMax, state: &[f32], out: &mut Vec<f32>) {
        let width = self.head.max_state_dim;
        let start = out.len();
        match &self.state_indices {
            None => out.extend(
                state
                    .iter()
                    .enumerate()
                    .map(|(i, v)| stats.normalize(i, *v)),
            ),
            Some(indices) => out.extend(indices.iter().map(|&i| stats.normalize(i, state[i]))),
        }
        out.resize(start + width, 0.0);
    }
}

/// Per-dimension min-max normalization to [−1, 1] (GR00T's default for LIBERO).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MinMax {
    /// Per-dimension minimum.
    pub min: Vec<f32>,
    /// Per-dimension maximum.
    pub max: Vec<f32>,
}

/// Ranges below this are treated as constant dimensions (mapped to 0).
const MIN_RANGE: f32 = 1e-6;

impl MinMax {
    /// Statistics over rows of width `dim`.
    pub fn from_rows(rows: &[f32], dim: usize) -> Self {
        let mut min = vec![f32::INFINITY; dim];
        let mut max = vec![f32::NEG_INFINITY; dim];
        for row in rows.chunks_exact(dim) {
            for (i, v) in row.iter().enumerate() {
                min[i] = min[i].min(*v);
                max[i] = max[i].max(*v);
            }
        }
        for i in 0..dim {
            if !min[i].is_finite() {
                (min[i], max[i]) = (0.0, 0.0);
            }
        }
        Self { min, max }
    }

    /// Values per row.
    pub fn dim(&self) -> usize {
        self.min.len()
    }

    /// Map one value of dimension `i` to [−1, 1].
    pub fn normalize(&self, i: usize, v: f32) -> f32 {
        let range = self.max[i] - self.min[i];
        if range < MIN_RANGE {
            0.0
        } else {
            2.0 * (v - self.min[i]) / range - 1.0
        }
    }

    /// Append `values` normalized and zero-padded to `width` (GR00T pads states to 64 and
    /// actions to 32).
    pub fn push_padded(&self, values: &[f32], width: usize, out: &mut Vec<f32>) {
        let start = out.len();
        out.extend(
            values
                .iter()
                .enumerate()
                .map(|(i, v)| self.normalize(i, *v)),
        );
        out.resize(start + width, 0.0);
    }

    /// Map a normalized value back, clamping to [−1, 1] first (the data range).
    pub fn denormalize(&self, i: usize, v: f32) -> f32 {
        let range = self.max[i] - self.min[i];
        (v.clamp(-1.0, 1.0) + 1.0) * 0.5 * range + self.min[i]
    }
}

/// State and action statistics, applied and inverted inside the policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// `min_max` (the only kind so far).
    pub kind: String,
    /// State statistics.
    pub state: MinMax,
    /// Action statistics.
    pub action: MinMax,
}

impl Normalization {
    /// Statistics that map states and actions in [−1, 1] to themselves, for policies built
    /// from random weights (benchmarks, backend parity tests) that have no data to measure.
    pub fn unit(state_dim: usize, action_dim: usize) -> Self {
        let unit = |dim| MinMax {
            min: vec![-1.0; dim],
            max: vec![1.0; dim],
        };
        Self {
            kind: "min_max".into(),
            state: unit(state_dim),
            action: unit(action_dim),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_max_round_trips_and_constant_dimensions_map_to_zero() {
        let stats = MinMax::from_rows(&[0.0, 5.0, 2.0, 5.0, 4.0, 5.0], 2);
        assert_eq!(
            (stats.min.clone(), stats.max.clone()),
            (vec![0.0, 5.0], vec![4.0, 5.0])
        );
        assert_eq!(stats.normalize(0, 0.0), -1.0);
        assert_eq!(stats.normalize(0, 4.0), 1.0);
        assert_eq!(stats.normalize(1, 5.0), 0.0);
        assert!((stats.denormalize(0, stats.normalize(0, 1.3)) - 1.3).abs() < 1e-6);
        assert_eq!(stats.denormalize(1, 0.7), 5.0);
        // Outside the data range: clamped.
        assert_eq!(stats.denormalize(0, 3.0), 4.0);
    }

    #[test]
    fn the_model_sees_the_selected_state_entries_normalized_and_padded() {
        let mut spec = PolicySpec {
            variant: Variant::Plain,
            head: ActionHeadConfig {
                max_state_dim: 5,
                ..ActionHeadConfig::gr00t_n15()
            },
            factorizer: FactorizerConfig::default(),
            patch_pool: 1,
            vl: StandInConfig::default(),
            encoder: EncoderSpec::PixelPatch(Default::default()),
            grid: [16, 16],
            foresight: None,
            state_dim: 3,
            state_indices: None,
            action_dim: 2,
            embodiment: 0,
            observation: Default::default(),
            object_place_dim: 0,
            backbone: None,
        };
        let stats = MinMax {
            min: vec![0.0, 0.0, 0.0],
            max: vec![2.0, 4.0, 8.0],
        };
        let mut out = Vec::new();
        spec.push_model_state(&stats, &[1.0, 4.0, 0.0], &mut out);
        assert_eq!(out, vec![0.0, 1.0, -1.0, 0.0, 0.0]);
        spec.state_indices = Some(vec![2, 0]);
        spec.validate().unwrap();
        out.clear();
        spec.push_model_state(&stats, &[1.0, 4.0, 0.0], &mut out);
        assert_eq!(out, vec![-1.0, 0.0, 0.0, 0.0, 0.0]);
        spec.state_indices = Some(vec![3]);
        let err = spec.validate().unwrap_err().to_string();
        assert!(
            err.contains("state_indices = [3]") && err.contains("3 state entries"),
            "{err}"
        );
        spec.state_indices = None;
        spec.object_place_dim = 6;
        let err = spec.validate().unwrap_err().to_string();
        assert!(
            err.contains("object_place_dim = 6") && err.contains("multiple of 4"),
            "{err}"
        );
    }

    /// Files written before the history existed read as history 1, and history 1 writes
    /// nothing new; the variants that roll out read the history, the others one frame; a
    /// history without a stride is refused by name.
    #[test]
    fn the_foresight_history_defaults_to_the_current_frame_and_needs_a_stride() {
        let model = ForesightConfig::paper();
        let foresight = ForesightSpec {
            model: model.clone(),
            rollout: RolloutConfig::default(),
            mean: vec![0.0; model.latent_dim],
            std: vec![1.0; model.latent_dim],
            history: 1,
            history_stride: 0,
        };
        let text = serde_json::to_string(&foresight).unwrap();
        assert!(!text.contains("history"), "{text}");
        let back: ForesightSpec = serde_json::from_str(&text).unwrap();
        assert_eq!(back, foresight);

        let mut spec = PolicySpec {
            variant: Variant::Oflow,
            head: ActionHeadConfig::gr00t_n15(),
            factorizer: FactorizerConfig::default(),
            patch_pool: 1,
            vl: StandInConfig {
                encoder_dim: model.latent_dim,
                ..StandInConfig::default()
            },
            encoder: EncoderSpec::PixelPatch(Default::default()),
            grid: model.grid,
            foresight: Some(ForesightSpec {
                history: 2,
                history_stride: 4,
                ..foresight
            }),
            state_dim: 2,
            state_indices: None,
            action_dim: 2,
            embodiment: 0,
            observation: Default::default(),
            object_place_dim: 0,
            backbone: None,
        };
        spec.vl.width = spec.head.backbone_embedding_dim;
        spec.head.objects = spec.object_branch();
        spec.validate().unwrap();
        assert_eq!((spec.history_frames(), spec.history_stride()), (2, 4));
        let text = serde_json::to_string(spec.foresight.as_ref().unwrap()).unwrap();
        assert!(text.contains(r#""history":2,"history_stride":4"#), "{text}");
        spec.variant = Variant::NoForesight;
        spec.head.objects = spec.object_branch();
        assert_eq!((spec.history_frames(), spec.history_stride()), (1, 0));
        spec.variant = Variant::NoOa;
        spec.head.objects = spec.object_branch();
        assert_eq!(spec.history_frames(), 2);
        spec.foresight.as_mut().unwrap().history_stride = 0;
        let err = spec.validate().unwrap_err().to_string();
        assert!(
            err.contains("foresight.history = 2") && err.contains("history_stride = 0"),
            "{err}"
        );
    }

    #[test]
    fn variants_parse_by_name() {
        for v in Variant::ALL {
            assert_eq!(v.name().parse::<Variant>().unwrap(), v);
        }
        let err = "full".parse::<Variant>().unwrap_err().to_string();
        assert!(err.contains("'full'") && err.contains("no-oa"), "{err}");
    }
}
