//! `oflow vl ...`: GR00T N1.5's vision-language backbone (Eagle 2.5) run in-process.
//!
//! `vl features` computes `backbone_features` from a GR00T checkpoint folder and the Eagle
//! processor folder, from images and an instruction (prompt built and tokenized as LeRobot's
//! GR00T pipeline does) or from already tokenized inputs (for parity checks against the
//! Python stack): what the action head cross-attends to. `vl tokenize` prints a prompt's
//! token ids.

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
    /// The token ids of an instruction with N images, as LeRobot's GR00T pipeline builds
    /// and tokenizes Eagle's prompt.
    Tokenize(TokenizeArgs),
}

#[derive(Args)]
pub struct TokenizeArgs {
    /// Eagle 2.5 processor folder (tokenizer files, processor_config.json,
    /// preprocessor_config.json, chat_template.json).
    #[arg(long)]
    eagle: PathBuf,
    /// The instruction (LeRobot's task string), written into the prompt as Python's
    /// `str([instruction])`.
    #[arg(long)]
    prompt: String,
    /// How many images (camera views) precede the instruction.
    #[arg(long, default_value_t = 1)]
    images: usize,
    /// Print {"prompt": …, "input_ids": […]} as JSON instead of the ids on one line.
    #[arg(long)]
    json: bool,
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
    #[arg(long, conflicts_with_all = ["image", "prompt"], required_unless_present = "image")]
    inputs: Option<PathBuf>,
    /// Camera images (PNG, any size: resized to the processor's tile), in the order the
    /// prompt lists them (LeRobot sorts cameras by key).
    #[arg(long, num_args = 1.., requires = "prompt")]
    image: Vec<PathBuf>,
    /// The instruction that goes with --image.
    #[arg(long, requires = "image")]
    prompt: Option<String>,
    /// Output: backbone_features [B, T, D] f32 and backbone_attention_mask [B, T] i64.
    #[arg(long)]
    out: PathBuf,
}

pub fn run(cmd: VlCommand) -> Result<()> {
    match cmd {
        VlCommand::Features(args) => features(args),
        VlCommand::Tokenize(args) => tokenize(args),
    }
}

fn tokenize(args: TokenizeArgs) -> Result<()> {
    let processor = oflow_vl::EagleProcessor::from_dir(&args.eagle)
        .with_context(|| format!("reading the Eagle processor in {}", args.eagle.display()))?;
    let prompt = processor.prompt(&args.prompt, args.images)?;
    let ids = processor.tokenizer().encode(&prompt)?;
    if args.json {
        let value = serde_json::json!({"prompt": prompt, "input_ids": ids});
        println!("{}", serde_json::to_string(&value)?);
    } else {
        let text: Vec<String> = ids.iter().map(u32::to_string).collect();
        println!("{}", text.join(" "));
    }
    Ok(())
}

/// What `vl features` runs on: `pixel_values` `[N, 3, S, S]` and `[B, T]` ids and mask.
struct Inputs {
    pixel_shape: Vec<usize>,
    pixels: Vec<f32>,
    ids_shape: Vec<usize>,
    ids: Vec<i64>,
    mask: Vec<i64>,
    source: String,
}

fn read_inputs(path: &Path) -> Result<Inputs> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let inputs = SafeTensors::deserialize(&bytes)
        .map_err(|e| anyhow!("{}: not a safetensors file: {e}", path.display()))?;
    let (pixel_shape, pixels) = tensor_f32(&inputs, path, "pixel_values", 4)?;
    let (ids_shape, ids) = tensor_i64(&inputs, path, "input_ids")?;
    let (mask_shape, mask) = tensor_i64(&inputs, path, "attention_mask")?;
    if ids_shape != mask_shape {
        bail!(
            "{}: input_ids is {ids_shape:?} but attention_mask is {mask_shape:?}",
            path.display()
        );
    }
    Ok(Inputs {
        pixel_shape,
        pixels,
        ids_shape,
        ids,
        mask,
        source: path.display().to_string(),
    })
}

fn prompt_inputs(eagle: &Path, images: &[PathBuf], prompt: &str) -> Result<Inputs> {
    let processor = oflow_vl::EagleProcessor::from_dir(eagle)
        .with_context(|| format!("reading the Eagle processor in {}", eagle.display()))?;
    let [th, tw] = processor.tile();
    let mut pixels = Vec::with_capacity(images.len() * 3 * th * tw);
    for path in images {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let image = oflow_data::decode_png(&bytes)
            .map_err(|e| anyhow!("{}: not a readable PNG: {e}", path.display()))?;
        let values = processor
            .pixel_values(&image.rgb, image.height as usize, image.width as usize)
            .with_context(|| format!("preprocessing {}", path.display()))?;
        pixels.extend(values);
    }
    let batch = processor.batch(&[(prompt, images.len())])?;
    Ok(Inputs {
        pixel_shape: vec![images.len(), 3, th, tw],
        pixels,
        ids_shape: batch.shape.to_vec(),
        ids: batch.input_ids,
        mask: batch.attention_mask,
        source: format!("{} image(s) and the prompt", images.len()),
    })
}

fn features(args: FeaturesArgs) -> Result<()> {
    let device = Device::flex();
    let Inputs {
        pixel_shape,
        pixels,
        ids_shape,
        ids,
        mask,
        source,
    } = match (&args.inputs, &args.prompt) {
        (Some(path), _) => read_inputs(path)?,
        (None, Some(prompt)) => prompt_inputs(&args.eagle, &args.image, prompt)?,
        (None, None) => {
            bail!("vl features needs --inputs FILE, or --image PNG… with --prompt TEXT")
        }
    };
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
        .with_context(|| format!("computing features of {source}"))?;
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
