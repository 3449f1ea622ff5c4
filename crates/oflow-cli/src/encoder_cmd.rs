//! `oflow encoder ...`: run an image encoder on files: raw features, or PCA maps of them.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use burn::tensor::{Device, Tensor, TensorData};
use clap::{Args, Subcommand};
use oflow_encoder::{EncoderSpec, ImageEncoder, PreprocessConfig, RgbRef, load_hf_dir};
use oflow_viz::{Image, Pca, RgbRange, panel_grid};
use safetensors::SafeTensors;

#[derive(Subcommand)]
pub enum EncoderCommand {
    /// DINOv2 features of images or of preprocessed pixel values.
    Features(FeaturesArgs),
    /// PCA maps of patch features (3 components as RGB), fitted jointly over all images.
    Pca(PcaArgs),
}

#[derive(Args)]
pub struct PcaArgs {
    /// Hugging Face DINOv2 folder (default preprocessing: shortest edge 256, crop 224).
    #[arg(long, conflicts_with = "encoder", required_unless_present = "encoder")]
    weights: Option<PathBuf>,
    /// Or a TOML file with an `[encoder]` table (any encoder, any preprocessing).
    #[arg(long)]
    encoder: Option<PathBuf>,
    /// PNG images.
    #[arg(long, num_args = 1.., required = true)]
    image: Vec<PathBuf>,
    /// Output PNG: one row per image, the model's view next to its PCA map.
    #[arg(long)]
    out: PathBuf,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Args)]
pub struct FeaturesArgs {
    /// Hugging Face folder with config.json and model.safetensors.
    #[arg(long)]
    weights: PathBuf,
    /// Preprocessed `pixel_values` [B, 3, H, W] (f32) in a safetensors file, as HF takes them.
    #[arg(long, conflicts_with = "image")]
    pixels: Option<PathBuf>,
    /// Name of the tensor inside --pixels.
    #[arg(long, default_value = "pixel_values")]
    pixels_key: String,
    /// PNG images, preprocessed like HF BitImageProcessor (shortest edge 256, crop 224).
    #[arg(long, num_args = 1..)]
    image: Vec<PathBuf>,
    /// Output safetensors: `last_hidden_state` [B, 1+R+N, C] and `patch_tokens` [B, N, C].
    #[arg(long)]
    out: PathBuf,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

fn read_pixels(path: &PathBuf, key: &str, device: &Device) -> Result<Tensor<4>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let st = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let view = st.tensor(key).map_err(|_| {
        anyhow::anyhow!(
            "{}: no tensor '{key}' (has: {}); pass --pixels-key",
            path.display(),
            st.names().join(", ")
        )
    })?;
    if view.dtype() != safetensors::Dtype::F32 || view.shape().len() != 4 || view.shape()[1] != 3 {
        bail!(
            "{}: tensor '{key}' is {:?} {:?}, expected F32 [B, 3, H, W]",
            path.display(),
            view.dtype(),
            view.shape()
        );
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let s = view.shape();
    Ok(Tensor::from_data(
        TensorData::new(values, [s[0], s[1], s[2], s[3]]),
        device,
    ))
}

fn to_bytes(t: Tensor<3>) -> Result<(Vec<usize>, Vec<u8>)> {
    let dims = t.dims().to_vec();
    let values: Vec<f32> = t
        .into_data()
        .try_to_vec()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    Ok((dims, values.iter().flat_map(|v| v.to_le_bytes()).collect()))
}

pub fn run(cmd: EncoderCommand) -> Result<()> {
    match cmd {
        EncoderCommand::Features(args) => features(args),
        EncoderCommand::Pca(args) => pca(args),
    }
}

fn read_png(path: &PathBuf) -> Result<oflow_data::RgbImage> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    oflow_data::decode_png(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// One PNG as the encoder sees it: the resized/cropped 8-bit view and its patch tokens.
pub(crate) struct EncodedImage {
    pub width: usize,
    pub height: usize,
    /// RGB bytes of the view, `height × width × 3`.
    pub view: Vec<u8>,
    /// `[1, patches, dim]`.
    pub tokens: Tensor<3>,
}

pub(crate) fn encode_png(
    encoder: &ImageEncoder,
    path: &PathBuf,
    device: &Device,
) -> Result<EncodedImage> {
    let img = read_png(path)?;
    let rgb = RgbRef {
        width: img.width,
        height: img.height,
        data: &img.rgb,
    };
    let (w, h, view) = encoder
        .view(rgb)
        .with_context(|| path.display().to_string())?;
    let tokens = encoder
        .encode(&[rgb], device)
        .with_context(|| path.display().to_string())?;
    Ok(EncodedImage {
        width: w as usize,
        height: h as usize,
        view,
        tokens,
    })
}

fn pca(args: PcaArgs) -> Result<()> {
    let device = oflow_core::device::parse_device(&args.device)?;
    let spec = match (&args.weights, &args.encoder) {
        (Some(weights), None) => EncoderSpec::Dinov2 {
            weights: weights.clone(),
            preprocess: PreprocessConfig::default(),
        },
        (None, Some(file)) => EncoderSpec::from_file(file)?,
        _ => bail!("give exactly one of --weights DIR or --encoder FILE.toml"),
    };
    let encoder = ImageEncoder::from_spec(&spec, &device)?;
    let patch = encoder.patch_size();
    // Images may differ in size, so each is encoded alone; the PCA is fitted over all of them.
    let mut views = Vec::new();
    let mut features = Vec::new();
    for path in &args.image {
        let encoded = encode_png(&encoder, path, &device)?;
        let tokens: Vec<f32> = encoded
            .tokens
            .into_data()
            .try_to_vec()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        views.push((encoded.width, encoded.height, encoded.view, features.len()));
        features.extend(tokens);
    }
    let dim = encoder.dim();
    let pca = Pca::fit(&features, dim, 3)?;
    let projected = pca.project(&features)?;
    let colors = RgbRange::fit(&projected).colors(&projected);
    let mut rows = Vec::new();
    for (w, h, view, offset) in views {
        let (gh, gw) = (h / patch, w / patch);
        let first = offset / dim;
        let map = Image::from_patch_colors(gh, gw, &colors[first..first + gh * gw])?;
        rows.push(vec![
            Image::from_rgb(w, h, view)?,
            map.resize_nearest(gw * patch, gh * patch),
        ]);
    }
    let figure = panel_grid(&rows, 4, [255, 255, 255]);
    oflow_core::artifact::write_atomic(&args.out, &figure.to_png()?)?;
    let ratio = pca.explained_variance_ratio();
    eprintln!(
        "{}: PCA of {} patch features ({}), explained variance {:.1} % / {:.1} % / {:.1} % -> {}",
        encoder.identity().label,
        features.len() / dim,
        args.image.len(),
        100.0 * ratio[0],
        100.0 * ratio[1],
        100.0 * ratio[2],
        args.out.display()
    );
    Ok(())
}

fn features(args: FeaturesArgs) -> Result<()> {
    let device = oflow_core::device::parse_device(&args.device)?;
    let (config, model) = load_hf_dir(&args.weights, &device)?;
    let pixels = match (&args.pixels, args.image.is_empty()) {
        (Some(path), true) => read_pixels(path, &args.pixels_key, &device)?,
        (None, false) => {
            let pre = PreprocessConfig::default();
            let mut data = Vec::new();
            let mut size = (0, 0);
            for path in &args.image {
                let img = read_png(path)?;
                let (w, h, values) = pre
                    .pixel_values(RgbRef {
                        width: img.width,
                        height: img.height,
                        data: &img.rgb,
                    })
                    .with_context(|| path.display().to_string())?;
                size = (h as usize, w as usize);
                data.extend(values);
            }
            Tensor::from_data(
                TensorData::new(data, [args.image.len(), 3, size.0, size.1]),
                &device,
            )
        }
        _ => bail!("give exactly one of --pixels FILE or --image PNG..."),
    };
    let hidden = model.forward(pixels)?;
    let patches = model.patch_tokens(hidden.clone());
    let (hs, hb) = to_bytes(hidden)?;
    let (ps, pb) = to_bytes(patches)?;
    let views = vec![
        (
            "last_hidden_state".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, hs.clone(), &hb)?,
        ),
        (
            "patch_tokens".to_string(),
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, ps.clone(), &pb)?,
        ),
    ];
    let meta = std::collections::HashMap::from([(
        "oflow.encoder".to_string(),
        serde_json::to_string(&config)?,
    )]);
    let bytes = safetensors::serialize(views, Some(meta))?;
    oflow_core::artifact::write_atomic(&args.out, &bytes)?;
    eprintln!(
        "{}: last_hidden_state {hs:?}, patch_tokens {ps:?} -> {}",
        config.model_type,
        args.out.display()
    );
    Ok(())
}
