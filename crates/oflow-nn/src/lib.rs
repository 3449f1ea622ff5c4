//! Neural building blocks shared by oflow's models: the project's single flow-matching
//! convention ([`flow`]: path, target, time samplers, Euler integration), deterministic noise
//! ([`noise`]), stable parameter ids for resumable optimizers ([`params`]), the safetensors
//! plumbing every checkpoint format shares ([`store`]), what the bench targets share ([`bench`](mod@bench):
//! median timing, parameter perturbation, f32 tensor files), and the DiT layers ([`embedding`],
//! [`norm`], [`attention`], [`rope`], [`activation`], [`linear`]) that the foresight model and the action expert are built
//! from.
//!
//! What it does not do: define a model, own a training loop, or read data. Models compose
//! these pieces and keep their own weight names.
//!
//! # Example
//!
//! ```
//! use burn::tensor::{Device, Tensor};
//! use oflow_nn::flow::{euler_sample, interpolate, velocity_target};
//! use oflow_nn::noise::{Stream, gaussian_tensor, rng_for};
//!
//! let device = Device::flex();
//! let data = Tensor::<2>::from_floats([[1.0, -2.0]], &device);
//! let noise = gaussian_tensor(&mut rng_for(0, 0, Stream::Noise), [1, 2], &device);
//! // The oracle velocity of the straight path brings Euler from noise to data.
//! let target = velocity_target(data.clone(), noise.clone());
//! let x = euler_sample::<2, ()>(noise.clone(), 4, |_, _| Ok(target.clone())).unwrap();
//! assert!((x - data.clone()).abs().max().into_scalar::<f32>() < 1e-6);
//! let halfway = interpolate(data, noise, Tensor::full([1, 2], 0.5, &device));
//! assert_eq!(halfway.dims(), [1, 2]);
//! ```

pub mod activation;
pub mod attention;
pub mod bench;
pub mod embedding;
pub mod flow;
pub mod init;
pub mod linear;
pub mod noise;
pub mod norm;
pub mod params;
pub mod rope;
pub mod store;

pub use attention::{Attention, AttentionConfig, AttentionMask, KeyValue};
pub use embedding::{SinusoidalConfig, TimestepEmbedder, TimestepEmbedderConfig};
pub use flow::{TIME_SCALE, TimeSampler};
pub use rope::{RopeConfig, RopeTables};
