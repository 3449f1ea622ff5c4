//! Stable parameter identities. burn gives every parameter a random id at construction, and
//! optimizer state is keyed by it; deriving the id from the parameter's module path instead
//! lets optimizer state saved by one process be matched to the same weights in the next.

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::tensor::Tensor;

struct PathIds {
    path: Vec<String>,
}

/// FNV-1a: stable across platforms and releases (unlike `DefaultHasher`).
fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

impl ModuleMapper for PathIds {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.id = ParamId::from(fnv1a(&self.path.join(".")));
        param
    }
}

/// Give every float parameter of `module` an id derived from its path (`blocks.3.attn.qkv.weight`).
pub fn stable_param_ids<M: Module>(module: M) -> M {
    module.map(&mut PathIds { path: Vec::new() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::ModuleVisitor;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    struct Ids(Vec<ParamId>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id);
        }
    }

    #[test]
    fn ids_follow_paths_not_construction() {
        let device = Device::flex();
        let ids = |m: &Vec<burn::nn::Linear>| {
            let mut v = Ids(Vec::new());
            m.visit(&mut v);
            v.0
        };
        let build = || {
            vec![
                LinearConfig::new(2, 3).init(&device),
                LinearConfig::new(3, 1).init(&device),
            ]
        };
        let (a, b) = (build(), build());
        assert_ne!(ids(&a), ids(&b), "burn's ids are random");
        let (a, b) = (stable_param_ids(a), stable_param_ids(b));
        let (ia, ib) = (ids(&a), ids(&b));
        assert_eq!(ia, ib);
        let mut unique = ia.clone();
        unique.sort_by_key(|id| id.val());
        unique.dedup();
        assert_eq!(
            unique.len(),
            4,
            "weight and bias of two layers: four distinct ids"
        );
    }
}
