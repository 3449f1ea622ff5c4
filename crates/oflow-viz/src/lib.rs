//! Figures for latent features, as the paper draws them: PCA of patch features with the first
//! three components as RGB, rendered per patch and laid out in grids of panels.
//!
//! PCA uses faer's symmetric eigensolver on the feature covariance; one fit can color several
//! sets of features (ground-truth and predicted latents) so their colors are comparable.
//!
//! Also: line plots of training curves with axes and labels ([`plot`]), and a categorical
//! palette with alpha blending for label maps such as K-means clusters.
//!
//! What it does not do: run encoders or models or read datasets. Callers produce feature
//! arrays and decide the layout.
//!
//! # Example
//!
//! ```
//! use oflow_viz::{Image, Pca, RgbRange, panel_grid};
//!
//! // A 2×3 patch grid of 4-d features: left column, middle column and right column differ.
//! let features: Vec<f32> = (0..6)
//!     .flat_map(|p| { let c = (p % 3) as f32; [c, 2.0 * c, 1.0 - c, (p / 3) as f32 * 0.1] })
//!     .collect();
//! let pca = Pca::fit(&features, 4, 3).unwrap();
//! let projected = pca.project(&features).unwrap();
//! let colors = RgbRange::fit(&projected).colors(&projected);
//! let map = Image::from_patch_colors(2, 3, &colors).unwrap().resize_nearest(42, 28);
//! let figure = panel_grid(&[vec![map]], 4, [255, 255, 255]);
//! assert_eq!((figure.width, figure.height), (50, 36));
//! assert!(pca.explained_variance_ratio()[0] > 0.9);
//! ```

mod image;
mod pca;
pub mod plot;

pub use image::{CATEGORICAL, Image, categorical, panel_grid};
pub use pca::{Pca, RgbRange};
pub use plot::{Bar, BarChart, LinePlot, Series};

/// Visualization errors.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// Array sizes do not fit together.
    #[error("{0}")]
    Shape(String),
    /// A numerical routine failed.
    #[error("{0}")]
    Numeric(String),
    /// PNG encoding failed.
    #[error("PNG encoding: {0}")]
    Encode(String),
}
