//! `oflow-probe`: linear probes of frozen encoder latents. How much of a scene quantity (the
//! manipulated object's position, the goal's, the gripper's) can a linear map read off one
//! frame's patch latents? Ridge regression from every token of the frame, flattened, to the
//! quantity's (x, y), with λ chosen on validation episodes and R² reported on disjoint test
//! episodes, per task and per quantity.
//!
//! It separates a visual pathway that cannot see the targets from a head that cannot use
//! them: if the probe's R² is low, no policy on these latents will find the object.
//!
//! [`ridge`] is the estimator on plain arrays (dual form, one eigendecomposition for every λ);
//! [`probe`](mod@probe) joins a LeRobot dataset that records `observation.environment_state` with a
//! latent cache made from it; [`masks`] scores K-means clusters of a frame's patches against
//! the object's pixel mask (IoU), beside the patch grid's own ceiling. What it does not do:
//! encode images, or train anything that a policy uses.
//!
//! # Example
//!
//! ```
//! use oflow_probe::ridge::{Rows, fit_ridge};
//!
//! // y = 2·x0 − x1 on two features: recovered exactly on held-out rows.
//! let x = [0.0f32, 1.0, 1.0, 0.0, 1.0, 1.0, 2.0, 0.5, 0.3, 0.9];
//! let y: Vec<f32> = x.chunks(2).map(|r| 2.0 * r[0] - r[1]).collect();
//! let (train, test) = (Rows { x: &x[..6], y: &y[..3] }, Rows { x: &x[6..], y: &y[3..] });
//! let fit = fit_ridge(2, 1, train, test, test, &[1e-6, 1.0]).unwrap();
//! assert!(fit.test_r2 > 0.999);
//! assert_eq!(fit.lambda, 1e-6);
//! ```

pub mod masks;
pub mod probe;
pub mod ridge;

use std::path::PathBuf;

pub use probe::{ProbeOptions, ProbeReport, QuantityProbe, TaskProbe, probe, probe_paths};

/// What can go wrong in a probe.
#[derive(Debug, thiserror::Error)]
pub enum ProbeError {
    /// The dataset records no privileged scene state.
    #[error(
        "{dataset}: the dataset has no 'observation.environment_state' column, so there is nothing to probe for \
         (datasets collected by `oflow sim collect` record it; re-collect older ones)"
    )]
    NoEnvironmentState {
        /// The dataset folder.
        dataset: PathBuf,
    },
    /// An input file is malformed.
    #[error("{path}: {message}")]
    Input {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Arrays or settings that do not fit.
    #[error("{0}")]
    Shape(String),
    /// A numerical failure.
    #[error("{0}")]
    Numeric(String),
    /// Reading the dataset failed.
    #[error(transparent)]
    Data(#[from] oflow_data::DataError),
    /// Reading the cache failed, or it was made from other data.
    #[error(transparent)]
    Latents(#[from] oflow_latents::LatentError),
}
