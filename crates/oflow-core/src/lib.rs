//! Shared plumbing for every oflow crate: turning a `--device` string into a burn
//! [`Device`](burn::tensor::Device), loading TOML configs with errors that name the file and
//! field, and writing artifacts atomically so a crash or bad input never leaves a half-written
//! file or folder that looks complete.
//!
//! This crate knows nothing about models, datasets or the command line; it holds only what
//! several of them need.
//!
//! # Example
//!
//! ```
//! use oflow_core::{artifact, device::DeviceSpec};
//!
//! // The default CPU backend is always compiled in (with the default `device` feature).
//! let spec: DeviceSpec = "flex".parse().unwrap();
//! let _device = spec.to_device().unwrap();
//!
//! // Atomic writes: readers see either the old file or the complete new one.
//! let dir = tempfile::tempdir().unwrap();
//! let path = dir.path().join("notes.txt");
//! artifact::write_atomic(&path, b"hello").unwrap();
//! assert_eq!(std::fs::read(&path).unwrap(), b"hello");
//! ```

pub mod artifact;
pub mod config;
#[cfg(feature = "device")]
pub mod device;
pub mod eval;

pub use artifact::ArtifactError;
pub use config::ConfigError;
#[cfg(feature = "device")]
pub use device::{DeviceError, DeviceSpec};
