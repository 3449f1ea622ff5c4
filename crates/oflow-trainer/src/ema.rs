//! Exponential moving average of model weights: after every optimizer step
//! `shadow ← decay · shadow + (1 − decay) · weights`, parameter by parameter (matched by id).
//!
//! The shadow is detached (it never takes part in a backward pass) and starts as a copy of the
//! initial weights. It does not decide what is saved; the stage loops do.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;

/// The averaged copy of a model.
#[derive(Debug, Clone)]
pub struct Ema<M> {
    decay: f64,
    shadow: M,
}

struct Collect {
    values: HashMap<ParamId, Tensor<1>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().detach();
        let n = value.shape().num_elements();
        self.values.insert(param.id, value.reshape([n]));
    }
}

struct Blend {
    decay: f32,
    values: HashMap<ParamId, Tensor<1>>,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(current) = self.values.remove(&param.id) else {
            return param;
        };
        let decay = self.decay;
        param.map(|shadow| {
            let dims = shadow.dims();
            (shadow * decay + current.reshape(dims) * (1.0 - decay)).detach()
        })
    }
}

struct Detach;

impl ModuleMapper for Detach {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| t.detach())
    }
}

impl<M: Module + Clone> Ema<M> {
    /// Start averaging from `model`'s current weights.
    pub fn new(model: &M, decay: f64) -> Self {
        Self {
            decay,
            shadow: model.clone().map(&mut Detach),
        }
    }

    /// Continue from a saved shadow (resume).
    pub fn from_shadow(shadow: M, decay: f64) -> Self {
        Self {
            decay,
            shadow: shadow.map(&mut Detach),
        }
    }

    /// Fold `model`'s weights into the average.
    pub fn update(&mut self, model: &M) {
        let mut collect = Collect {
            values: HashMap::new(),
        };
        model.visit(&mut collect);
        let mut blend = Blend {
            decay: self.decay as f32,
            values: collect.values,
        };
        self.shadow = self.shadow.clone().map(&mut blend);
    }

    /// The averaged weights.
    pub fn shadow(&self) -> &M {
        &self.shadow
    }

    /// The decay.
    pub fn decay(&self) -> f64 {
        self.decay
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::Device;

    fn weights(m: &Linear) -> Vec<f32> {
        m.weight.val().into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn shadow_is_the_exponential_average() {
        let device = Device::flex();
        let a = oflow_nn::params::stable_param_ids(LinearConfig::new(3, 2).init(&device));
        let b = a.clone().map(&mut Blend {
            decay: 0.0,
            values: HashMap::from([(a.weight.id, Tensor::<1>::ones([6], &device))]),
        });
        let mut ema = Ema::new(&a, 0.9);
        ema.update(&b);
        let expected: Vec<f32> = weights(&a).iter().map(|w| 0.9 * w + 0.1).collect();
        for (got, want) in weights(ema.shadow()).iter().zip(&expected) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        // Decay 0 follows the model exactly.
        let mut follow = Ema::new(&a, 0.0);
        follow.update(&b);
        assert_eq!(weights(follow.shadow()), vec![1.0; 6]);
    }
}
