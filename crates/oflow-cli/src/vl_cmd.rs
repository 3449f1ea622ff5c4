//! `oflow vl ...`: GR00T N1.5's vision-language backbone (Eagle 2.5) run in-process.
//!
//! `vl features` computes `backbone_features` from a GR00T checkpoint folder and the Eagle
//! processor folder, on already tokenized inputs (the tokenizer and prompt builder are not
//! in oflow yet): what the action head cross-attends to, for parity checks against the
//! Python stack and for precomputing ψ.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use burn::tensor::{Device, Int, Tensor, TensorData};
use clap::{Args, Subcommand};
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

#[derive(Subcommand)]
pub enum VlCommand {
    /// `backbone_features` of tokenized inputs, as GR00T N1.5's backbone computes them.
    Features(FeaturesArgs),
}

#[derive(Args)]
pub struct FeaturesArgs {
    /// GR00T N1.5 checkpoint folder: config.json (with backbone_cfg) and the weights
    /// (model.safetensors.index.json and its shards, or model.safetensors).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Eagle 2.5 processor folder (its config.json with vision_config and text_config).
    #[arg(long)]
    eagle: PathBuf,
    /// Inputs: pixel_values [N, 3, S, S] f32 (normalized), input_ids and attention_mask
    /// [B, T] i64, with (S/14)² image tokens per image.
    #[arg(long)]
    inputs: PathBuf,
    /// Output: backbone_features [B, T, D] f32 and backbone_attention_mask [B, T] i64.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(cmd: VlCommand) -> Result<()> {
    match cmd {
        VlCommand::Features(args) => features(args),
    }
}

fn features(args: FeaturesArgs) -> Result<()> {
    let device = Device::flex();
    let bytes = std::fs::read(&args.inputs)
        .with_context(|| format!("reading {}", args.inputs.display()))?;
    let inputs = SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow!("{}: not a safetensors file: {e}", args.inputs.display()))?;
    let (pixel_shape, pixels) = tensor_f32(&inputs, &args.inputs, "pixel_values", 4)?;
    let (ids_shape, ids) = tensor_i64(&inputs, &args.inputs, "input_ids")?;
    let (mask_shape, mask) = tensor_i64(&inputs, &args.inputs, "attention_mask")?;
    if ids_shape != mask_shape {
        bail!(
            "{}: input_ids is {ids_shape:?} but attention_mask is {mask_shape:?}",
            args.inputs.display()
        );
    }
    let start = std::time::Instant::now();
    let (config, backbone) = oflow_vl::load_groot_backbone(&args.checkpoint, &args.eagle, &device)
        .context("loading the GR00T backbone")?;
    let loaded = start.elapsed().as_secs_f64();
    let [b, t] = [ids_shape[0], ids_shape[1]];
    let pixels = Tensor::<4>::from_data(TensorData::new(pixels, pixel_shape.clone()), &device);
    let ids_tensor = Tensor::<2, Int>::from_data(TensorData::new(ids, [b, t]), &device);
    let mask_tensor = Tensor::<2, Int>::from_data(TensorData::new(mask.clone(), [b, t]), &device);
    let features = backbone
        .features(pixels, ids_tensor, mask_tensor)
        .with_context(|| format!("computing features of {}", args.inputs.display()))?;
    let [_, _, d] = features.dims();
    let values: Vec<f32> = features
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| anyhow!("reading the features back: {e:?}"))?;
    let feature_bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mask_bytes: Vec<u8> = mask.iter().flat_map(|v| v.to_le_bytes()).collect();
    let views = vec![
        (
            "backbone_features".to_string(),
            TensorView::new(Dtype::F32, vec![b, t, d], &feature_bytes)?,
        ),
        (
            "backbone_attention_mask".to_string(),
            TensorView::new(Dtype::I64, vec![b, t], &mask_bytes)?,
        ),
    ];
    let metadata: BTreeMap<String, String> = [
        ("oflow.kind".to_string(), "backbone_features".to_string()),
        (
            "oflow.checkpoint".to_string(),
            args.checkpoint.display().to_string(),
        ),
        (
            "oflow.decoder_layers".to_string(),
            config.text.num_hidden_layers.to_string(),
        ),
    ]
    .into();
    let mut out = safetensors::serialize(views, Some(metadata.into_iter().collect()))?;
    oflow_nn::store::sort_safetensors_metadata(&mut out).map_err(|e| anyhow!(e))?;
    oflow_core::artifact::write_atomic(&args.out, &out)?;
    eprintln!(
        "{}: backbone_features [{b}, {t}, {d}] of {} image(s), {t} tokens; loaded in {loaded:.1} s, \
         computed in {:.1} s",
        args.out.display(),
        pixel_shape[0],
        start.elapsed().as_secs_f64() - loaded
    );
    Ok(())
}

fn tensor_f32(
    file: &SafeTensors<'_>,
    path: &Path,
    name: &str,
    rank: usize,
) -> Result<(Vec<usize>, Vec<f32>)> {
    let view = file
        .tensor(name)
        .map_err(|_| anyhow!("{}: no tensor '{name}'", path.display()))?;
    if view.dtype() != Dtype::F32 || view.shape().len() != rank {
        bail!(
            "{}: tensor '{name}' is {:?} {:?}, expected f32 of rank {rank}",
            path.display(),
            view.dtype(),
            view.shape()
        );
    }
    let values = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    Ok((view.shape().to_vec(), values))
}

fn tensor_i64(file: &SafeTensors<'_>, path: &Path, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
    let view = file
        .tensor(name)
        .map_err(|_| anyhow!("{}: no tensor '{name}'", path.display()))?;
    if view.dtype() != Dtype::I64 || view.shape().len() != 2 {
        bail!(
            "{}: tensor '{name}' is {:?} {:?}, expected i64 [B, T]",
            path.display(),
            view.dtype(),
            view.shape()
        );
    }
    let values = view
        .data()
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    Ok((view.shape().to_vec(), values))
}
