//! What the crates' bench targets share, so that every timing and every parity export is made
//! the same way: the median of N timed calls after one warm-up, a perturbation of every
//! parameter (zero-initialized layers would make a parity check of outputs vacuous), and an
//! f32 safetensors writer for inputs and outputs.
//!
//! What it does not do: time anything itself, or hold a benchmark's shapes.

use std::path::Path;
use std::time::Instant;

use burn::module::{ModuleMapper, Param};
use burn::tensor::{Distribution, Tensor};

/// The median of `xs` (the mean of the middle two for an even count); NaN for none.
pub fn median(mut xs: Vec<f64>) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    if n % 2 == 1 {
        xs[n / 2]
    } else {
        (xs[n / 2 - 1] + xs[n / 2]) / 2.0
    }
}

/// The median wall time in seconds of `reps` calls of `run`, after one untimed warm-up call.
pub fn median_time(reps: usize, mut run: impl FnMut()) -> f64 {
    run();
    median(
        (0..reps)
            .map(|_| {
                let start = Instant::now();
                run();
                start.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// A [`ModuleMapper`] that adds `N(0, std²)` to every float parameter.
pub struct Perturb(pub f64);

impl ModuleMapper for Perturb {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let std = self.0;
        param.map(|t| {
            let noise = Tensor::random(t.shape(), Distribution::Normal(0.0, std), &t.device());
            t + noise
        })
    }
}

/// One named f32 tensor for [`write_f32_safetensors`]: its dims and row-major values.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// The tensor's name, dims and values, read back from the device.
pub fn named<const D: usize>(name: &str, t: Tensor<D>) -> NamedTensor {
    let dims = t.dims().to_vec();
    let values = t
        .into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("converted to f32");
    (name.to_string(), dims, values)
}

/// Write `tensors` to `path` as f32 safetensors (no metadata). An error names the file.
pub fn write_f32_safetensors(path: &Path, tensors: &[NamedTensor]) -> Result<(), String> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, values)| values.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let mut views = Vec::with_capacity(tensors.len());
    for ((name, dims, values), bytes) in tensors.iter().zip(&bytes) {
        let view =
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, dims.clone(), bytes)
                .map_err(|e| {
                    format!(
                        "{}: tensor '{name}' has {} values for dims {dims:?}: {e}",
                        path.display(),
                        values.len()
                    )
                })?;
        views.push((name.clone(), view));
    }
    safetensors::serialize_to_file(views, None, path)
        .map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::Module;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    #[test]
    fn the_median_is_the_middle_value() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(Vec::new()).is_nan());
        let mut calls = 0;
        let _ = median_time(3, || calls += 1);
        assert_eq!(calls, 4, "one warm-up and three timed calls");
    }

    #[test]
    fn perturbed_parameters_move_and_written_tensors_read_back() {
        let device = Device::flex();
        let linear = LinearConfig::new(3, 2).init(&device);
        let before = linear.weight.val().into_data().try_to_vec::<f32>().unwrap();
        let linear = linear.map(&mut Perturb(0.1));
        let after = linear.weight.val().into_data().try_to_vec::<f32>().unwrap();
        assert!(before.iter().zip(&after).all(|(a, b)| a != b));

        let dir = std::env::temp_dir().join(format!("oflow-nn-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.safetensors");
        let t = named("w", linear.weight.val());
        write_f32_safetensors(&path, std::slice::from_ref(&t)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w = st.tensor("w").unwrap();
        assert_eq!(w.shape(), t.1.as_slice());
        let read: Vec<f32> = w
            .data()
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(read, t.2);
        let bad = ("x".to_string(), vec![2, 2], vec![1.0]);
        let err = write_f32_safetensors(&path, &[bad]).unwrap_err();
        assert!(
            err.contains("tensor 'x' has 1 values for dims [2, 2]"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
