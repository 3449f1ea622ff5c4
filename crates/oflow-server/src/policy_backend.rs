//! [`PolicyBackend`]: an [`oflow_policy::Policy`] behind the server's [`Backend`] trait.

use oflow_encoder::RgbRef;
use oflow_policy::{Policy, PolicyInput};

use crate::protocol::{InputSpec, Observation};
use crate::worker::Backend;

/// A loaded policy, served.
pub struct PolicyBackend {
    policy: Policy,
}

impl PolicyBackend {
    /// Wrap a policy.
    pub fn new(policy: Policy) -> Self {
        Self { policy }
    }

    /// The policy.
    pub fn policy(&self) -> &Policy {
        &self.policy
    }
}

impl Backend for PolicyBackend {
    fn spec(&self) -> InputSpec {
        let p = &self.policy;
        let mut info = vec![
            ("variant".to_string(), p.spec().variant.name().to_string()),
            ("file".to_string(), p.path().display().to_string()),
            ("encoder".to_string(), p.encoder().identity().label.clone()),
            ("embodiment".to_string(), p.spec().embodiment.to_string()),
        ];
        if let Some(sha) = p.foresight_sha256() {
            info.push(("foresight_sha256".to_string(), sha.to_string()));
        }
        if let Some(backbone) = &p.spec().backbone {
            info.push((
                "backbone".to_string(),
                backbone.checkpoint.display().to_string(),
            ));
        }
        InputSpec {
            action_horizon: p.horizon(),
            action_dim: p.action_dim(),
            state_dim: p.state_dim(),
            image_size: p.image_size(),
            // DINOv2 crops 224×224 after resizing: that size goes through unchanged.
            preferred_image_size: [224, 224],
            info,
        }
    }

    fn infer(&mut self, batch: &[Observation], seed: u64) -> Result<Vec<Vec<f32>>, String> {
        let inputs: Vec<PolicyInput<'_>> = batch
            .iter()
            .map(|o| PolicyInput {
                image: RgbRef {
                    width: o.width as u32,
                    height: o.height as u32,
                    data: &o.rgb,
                },
                state: &o.state,
                instruction: &o.prompt,
                history: &[],
            })
            .collect();
        self.policy
            .infer(&inputs, seed)
            .map(|inference| inference.actions)
            .map_err(|e| format!("oflow serve: inference failed: {e}"))
    }
}
