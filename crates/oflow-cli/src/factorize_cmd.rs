//! `oflow factorize` (hierarchical K-means over a `features` tensor in a safetensors file),
//! `oflow factorize viz` (per-patch cluster maps of one image at several K, the paper's
//! figure) and `oflow factorize masks` (how well the best cluster of each frame covers the
//! task's object mask, on held-out simulator episodes).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use burn::tensor::{Int, Tensor, TensorData};
use clap::{Args, Subcommand};
use oflow_encoder::{EncoderSpec, ImageEncoder};
use oflow_factorization::{FactorizerConfig, KMeansConfig};
use oflow_viz::{Image, categorical, panel_grid, plot::draw_text};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct FactorizeCmd {
    #[command(subcommand)]
    viz: Option<FactorizeSub>,
    #[command(flatten)]
    run: FactorizeArgs,
}

#[derive(Subcommand)]
enum FactorizeSub {
    /// Per-patch cluster maps over an image for several K (PNG).
    Viz(VizArgs),
    /// Object-mask IoU of the best K-means cluster per frame, on scripted-expert episodes
    /// rendered with the simulator's masks of each task's object (a diagnostic of the encoder).
    Masks(MasksArgs),
}

#[derive(Args)]
struct MasksArgs {
    /// Encoder config (configs/encoders/*.toml).
    #[arg(long)]
    encoder: PathBuf,
    /// Task name, a comma-separated list, or `all`.
    #[arg(long, default_value = "all")]
    task: String,
    /// Scripted-expert episodes per task.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// First episode seed (episode k uses seed + k): keep it away from the training data's
    /// seeds (from 0) and the policy evaluation ranges (10000, 30000).
    #[arg(long, default_value_t = 20_000)]
    seed: u64,
    /// Use every N-th step of each episode.
    #[arg(long, default_value_t = 4)]
    every: usize,
    /// Rendered image side (the training data's).
    #[arg(long, default_value_t = oflow_sim::DEFAULT_IMAGE_SIZE)]
    size: u32,
    /// Cluster counts; a frame's score is its best cluster over all of them.
    #[arg(long, value_delimiter = ',', default_value = "2,4,8")]
    k: Vec<usize>,
    /// Lloyd iterations at most.
    #[arg(long, default_value_t = 8)]
    iters: usize,
    /// Seed of the k-means++ draws.
    #[arg(long, default_value_t = 0)]
    kmeans_seed: u64,
    /// A frame is covered when its best cluster's IoU reaches this.
    #[arg(long, default_value_t = 0.5)]
    threshold: f64,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Args)]
struct FactorizeArgs {
    /// Safetensors file holding the features `[B, L, d]` (f32, f16, bf16 or f64).
    #[arg(long, required = true)]
    features: Option<PathBuf>,
    /// Name of the features tensor in that file.
    #[arg(long, default_value = "features")]
    key: String,
    /// Cluster counts, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    k: Vec<usize>,
    /// Lloyd iterations at most.
    #[arg(long, default_value_t = 8)]
    iters: usize,
    /// Optional early stop (relative to the mean feature variance, as scikit-learn's tol).
    #[arg(long)]
    tolerance: Option<f64>,
    /// Seed of the k-means++ draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output safetensors file: `centroids_k{K}` `[B, K, d]`, `assignments_k{K}` `[B, L]`,
    /// `inertia_k{K}` `[B]`, `sizes_k{K}` `[B, K]`.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// Replace an existing output file (only once the new one is complete).
    #[arg(long)]
    overwrite: bool,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

#[derive(Args)]
struct VizArgs {
    /// A PNG image.
    #[arg(long)]
    image: PathBuf,
    /// Encoder config (configs/encoders/*.toml).
    #[arg(long)]
    encoder: PathBuf,
    /// Cluster counts, one panel each.
    #[arg(long, value_delimiter = ',', default_value = "2,4,6,8,12")]
    k: Vec<usize>,
    /// Lloyd iterations at most.
    #[arg(long, default_value_t = 8)]
    iters: usize,
    /// Seed of the k-means++ draws.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

pub fn run(cmd: FactorizeCmd) -> Result<()> {
    match cmd.viz {
        Some(FactorizeSub::Viz(args)) => viz(args),
        Some(FactorizeSub::Masks(args)) => masks(args),
        None => factorize(cmd.run),
    }
}

fn factorize(args: FactorizeArgs) -> Result<()> {
    let (input, out) = match (&args.features, &args.out) {
        (Some(i), Some(o)) => (i.clone(), o.clone()),
        _ => bail!("give --features IN.safetensors and --out OUT.safetensors"),
    };
    if same_file(&input, &out) {
        bail!(
            "--out {} is the input file: write the clusters elsewhere so the features are kept",
            out.display()
        );
    }
    if out.exists() && !args.overwrite {
        bail!(
            "{} exists: pass --overwrite to replace it (it is kept until the new file is complete)",
            out.display()
        );
    }
    let device = oflow_core::device::parse_device(&args.device)?;
    let (shape, values) = read_features(&input, &args.key)?;
    let config = FactorizerConfig {
        levels: args.k.clone(),
        iters: args.iters,
        tolerance: args.tolerance,
        seed: args.seed,
        local_trials: None,
    };
    let factorizer = config.init()?;
    let features = Tensor::<3>::from_data(TensorData::new(values, shape), &device);
    let start = std::time::Instant::now();
    let result = factorizer
        .forward(features)
        .with_context(|| format!("{}: tensor '{}'", input.display(), args.key))?;
    let secs = start.elapsed().as_secs_f64();

    let [b, l, d] = shape;
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut summary = Vec::new();
    for level in &result.levels {
        let k = level.k;
        let centroids = floats(level.centroids.clone())?;
        let inertia = floats(level.inertia.clone())?;
        let assignments = ints(level.assignments.clone())?;
        let sizes: Vec<i64> = level.sizes.iter().flatten().map(|s| *s as i64).collect();
        summary.push(format!(
            "K={k}: inertia {:.4e}",
            inertia.iter().map(|v| *v as f64).sum::<f64>()
        ));
        tensors.push((
            format!("centroids_k{k}"),
            Dtype::F32,
            vec![b, k, d],
            f32_bytes(&centroids),
        ));
        tensors.push((
            format!("assignments_k{k}"),
            Dtype::I64,
            vec![b, l],
            i64_bytes(&assignments),
        ));
        tensors.push((
            format!("inertia_k{k}"),
            Dtype::F32,
            vec![b],
            f32_bytes(&inertia),
        ));
        tensors.push((
            format!("sizes_k{k}"),
            Dtype::I64,
            vec![b, k],
            i64_bytes(&sizes),
        ));
    }
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| anyhow!("{name}: {e}"))
        })
        .collect::<Result<Vec<_>>>()?;
    let metadata = BTreeMap::from([
        ("oflow.kind".to_string(), "factorization".to_string()),
        ("oflow.config".to_string(), serde_json::to_string(&config)?),
        ("oflow.source".to_string(), input.display().to_string()),
    ]);
    let bytes = serialize_sorted(views, metadata)?;
    oflow_core::artifact::write_atomic(&out, &bytes)?;
    eprintln!(
        "{b} frames of {l} x {d} from {} in {:.3} s ({:.2} ms/frame); {} -> {}",
        input.display(),
        secs,
        1e3 * secs / b as f64,
        summary.join(", "),
        out.display()
    );
    Ok(())
}

/// `safetensors::serialize` with the metadata in key order, so the same command writes the
/// same bytes.
fn serialize_sorted<'a>(
    views: Vec<(String, TensorView<'a>)>,
    metadata: BTreeMap<String, String>,
) -> Result<Vec<u8>> {
    let mut bytes = safetensors::serialize(views, Some(metadata.into_iter().collect()))?;
    oflow_nn::store::sort_safetensors_metadata(&mut bytes).map_err(|e| anyhow!(e))?;
    Ok(bytes)
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// The `[B, L, d]` features of `path`, converted to f32.
fn read_features(path: &Path, key: &str) -> Result<([usize; 3], Vec<f32>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let file = SafeTensors::deserialize(&bytes)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let view = file.tensor(key).map_err(|_| {
        let mut names = file.names();
        names.sort();
        anyhow!(
            "{}: no tensor '{key}' (has: {}); pass --key NAME",
            path.display(),
            names.join(", ")
        )
    })?;
    let shape: [usize; 3] = view.shape().try_into().map_err(|_| {
        anyhow!(
            "{}: tensor '{key}' has shape {:?}, expected [B, L, d] (frames, patches, width)",
            path.display(),
            view.shape()
        )
    })?;
    let data = view.data();
    let values: Vec<f32> = match view.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect(),
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        other => bail!(
            "{}: tensor '{key}' is {other:?}, expected a float tensor (F32, F16, BF16 or F64)",
            path.display()
        ),
    };
    Ok((shape, values))
}

fn floats<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .map_err(|e| anyhow!("{e:?}"))
}

fn ints(t: Tensor<2, Int>) -> Result<Vec<i64>> {
    t.into_data()
        .convert::<i64>()
        .try_to_vec::<i64>()
        .map_err(|e| anyhow!("{e:?}"))
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn i64_bytes(v: &[i64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn viz(args: VizArgs) -> Result<()> {
    let device = oflow_core::device::parse_device(&args.device)?;
    let spec = EncoderSpec::from_file(&args.encoder)?;
    let encoder = ImageEncoder::from_spec(&spec, &device)?;
    let crate::encoder_cmd::EncodedImage {
        width: w,
        height: h,
        view,
        tokens: features,
    } = crate::encoder_cmd::encode_png(&encoder, &args.image, &device)?;
    let patch = encoder.patch_size();
    let (rows, cols) = (h / patch, w / patch);
    let tokens = features.dims()[1];
    if tokens != rows * cols {
        bail!(
            "{}: the encoder returned {tokens} patch tokens for a {w}x{h} view, expected {rows}x{cols}",
            args.image.display()
        );
    }
    let view = Image::from_rgb(w, h, view)?;
    // Panels are drawn at least 224 px wide so labels stay readable on small views.
    let scale = (224 / w.max(1)).max(1);
    let view_panel = view.resize_nearest(w * scale, h * scale);
    let mut panels = vec![labeled(view_panel.clone(), "input")];
    let mut summary = Vec::new();
    for &k in &args.k {
        let kmeans = KMeansConfig {
            iters: args.iters,
            seed: args.seed,
            ..KMeansConfig::new(k)
        }
        .init()?;
        let clustering = kmeans
            .forward(features.clone())
            .with_context(|| format!("{}: K = {k}", args.image.display()))?;
        let labels = ints(clustering.assignments)?;
        let colors: Vec<[u8; 3]> = labels.iter().map(|c| categorical(*c as usize)).collect();
        let map = Image::from_patch_colors(rows, cols, &colors)?
            .resize_nearest(cols * patch * scale, rows * patch * scale);
        let panel = view_panel.blend(&map, 0.6)?;
        summary.push(format!("K={k}: sizes {:?}", clustering.sizes[0]));
        panels.push(labeled(panel, &format!("K={k}")));
    }
    let figure = panel_grid(&[panels], 4, [255, 255, 255]);
    oflow_core::artifact::write_atomic(&args.out, &figure.to_png()?)?;
    eprintln!(
        "{}: {rows}x{cols} patches, {}; {} -> {}",
        encoder.identity().label,
        args.image.display(),
        summary.join("; "),
        args.out.display()
    );
    Ok(())
}

/// A panel with a caption strip on top.
fn labeled(panel: Image, text: &str) -> Image {
    let mut out = Image::filled(panel.width, panel.height + 14, [255, 255, 255]);
    draw_text(&mut out, 2, 3, text, [0, 0, 0], 1);
    out.blit(&panel, 0, 14);
    out
}

/// One task's frames: every `every`-th step of its expert episodes, with the object's mask.
struct MaskFrames {
    images: Vec<oflow_sim::Image>,
    masks: Vec<Vec<bool>>,
}

fn mask_frames(task: oflow_sim::Task, args: &MasksArgs) -> Result<MaskFrames> {
    let mut out = MaskFrames {
        images: Vec::new(),
        masks: Vec::new(),
    };
    for k in 0..args.episodes as u64 {
        let config = oflow_sim::EnvConfig::new(task, args.seed + k).with_image_size(args.size);
        let mut env = oflow_sim::Env::new(config.clone())?;
        let mut expert = oflow_sim::Expert::new(&config);
        let mut step = 0usize;
        while !env.done() {
            if step.is_multiple_of(args.every) {
                out.images.push(env.render());
                out.masks.push(env.target_mask());
            }
            let action = expert.act(&env);
            env.step(action)?;
            step += 1;
        }
    }
    Ok(out)
}

/// `mask` (`size`×`size`) in the encoder's view: the same resize and crop as the image,
/// applied to a white-on-black picture of it, thresholded at one half.
fn mask_in_view(
    encoder: &ImageEncoder,
    mask: &[bool],
    size: u32,
) -> Result<(Vec<bool>, [usize; 2])> {
    let rgb: Vec<u8> = mask
        .iter()
        .flat_map(|&m| if m { [255u8; 3] } else { [0u8; 3] })
        .collect();
    let (w, h, view) = encoder.view(oflow_encoder::RgbRef {
        width: size,
        height: size,
        data: &rgb,
    })?;
    let on = view.chunks_exact(3).map(|px| px[0] >= 128).collect();
    Ok((on, [h as usize, w as usize]))
}

#[derive(serde::Serialize)]
struct TaskMasks {
    task: String,
    /// Frames scored (the object visible).
    frames: usize,
    /// Frames without a visible object (hidden by the gripper or gone), not scored.
    skipped: usize,
    /// Fraction of scored frames whose best cluster reaches the threshold.
    covered: f64,
    /// Mean of the best cluster's IoU.
    mean_iou: f64,
    /// Per K: mean over frames of that K's best cluster's IoU.
    mean_iou_per_k: BTreeMap<usize, f64>,
    /// Mean over frames of the best IoU any union of whole patches reaches.
    mean_patch_ceiling: f64,
    /// Fraction of frames whose patch ceiling reaches the threshold: no clustering of these
    /// patches can cover more.
    ceiling_covered: f64,
    /// Mean object size in pixels of the rendered frame.
    mean_object_pixels: f64,
}

fn masks(args: MasksArgs) -> Result<()> {
    if args.every == 0 || args.episodes == 0 {
        bail!("--every and --episodes must be at least 1");
    }
    if !(0.0..=1.0).contains(&args.threshold) {
        bail!("--threshold {}: expected an IoU in [0, 1]", args.threshold);
    }
    if args.k.is_empty() || args.k.contains(&0) {
        bail!("--k {:?}: expected cluster counts of at least 1", args.k);
    }
    let device = oflow_core::device::parse_device(&args.device)?;
    let spec = EncoderSpec::from_file(&args.encoder)?;
    let encoder = ImageEncoder::from_spec(&spec, &device)?;
    let patch = encoder.patch_size();
    let kmeans = args
        .k
        .iter()
        .map(|&k| {
            KMeansConfig {
                iters: args.iters,
                seed: args.kmeans_seed,
                ..KMeansConfig::new(k)
            }
            .init()
            .map_err(anyhow::Error::from)
        })
        .collect::<Result<Vec<_>>>()?;
    let mut report = Vec::new();
    for task in crate::sim_cmd::parse_tasks(&args.task)? {
        let frames = mask_frames(task, &args).with_context(|| format!("{task}: rendering"))?;
        let mut scored = TaskMasks {
            task: task.name().to_string(),
            frames: 0,
            skipped: 0,
            covered: 0.0,
            mean_iou: 0.0,
            mean_iou_per_k: args.k.iter().map(|&k| (k, 0.0)).collect(),
            mean_patch_ceiling: 0.0,
            ceiling_covered: 0.0,
            mean_object_pixels: 0.0,
        };
        // Batches bound memory for wide encoders.
        for (images, masks) in frames.images.chunks(64).zip(frames.masks.chunks(64)) {
            let refs: Vec<_> = images
                .iter()
                .map(|i| oflow_encoder::RgbRef {
                    width: i.width,
                    height: i.height,
                    data: &i.rgb,
                })
                .collect();
            let tokens = encoder.encode(&refs, &device)?;
            let labels = kmeans
                .iter()
                .map(|km| {
                    let c = km
                        .forward(tokens.clone())
                        .with_context(|| format!("{task}: K = {}", km.config().k))?;
                    ints(c.assignments)
                })
                .collect::<Result<Vec<_>>>()?;
            let per_frame = tokens.dims()[1];
            for (f, mask) in masks.iter().enumerate() {
                let (view_mask, view) = mask_in_view(&encoder, mask, args.size)?;
                let grid = [view[0] / patch, view[1] / patch];
                if grid[0] * grid[1] != per_frame {
                    bail!(
                        "{}: {per_frame} patch tokens for a {}x{} view of patch {patch}, expected {}",
                        args.encoder.display(),
                        view[0],
                        view[1],
                        grid[0] * grid[1]
                    );
                }
                let Some(ceiling) = oflow_probe::masks::patch_ceiling_iou(grid, &view_mask, view)?
                else {
                    scored.skipped += 1;
                    continue;
                };
                let mut best = 0.0f64;
                for (level, k) in labels.iter().zip(&args.k) {
                    let assignments: Vec<usize> = level[f * per_frame..(f + 1) * per_frame]
                        .iter()
                        .map(|&c| c as usize)
                        .collect();
                    let iou =
                        oflow_probe::masks::best_cluster_iou(&assignments, grid, &view_mask, view)?
                            .map_or(0.0, |o| o.iou);
                    *scored
                        .mean_iou_per_k
                        .get_mut(k)
                        .expect("every K has an entry") += iou;
                    best = best.max(iou);
                }
                scored.frames += 1;
                scored.mean_iou += best;
                scored.covered += f64::from(u8::from(best >= args.threshold));
                scored.mean_patch_ceiling += ceiling;
                scored.ceiling_covered += f64::from(u8::from(ceiling >= args.threshold));
                scored.mean_object_pixels += mask.iter().filter(|&&m| m).count() as f64;
            }
        }
        let n = scored.frames.max(1) as f64;
        for v in [
            &mut scored.covered,
            &mut scored.mean_iou,
            &mut scored.mean_patch_ceiling,
            &mut scored.ceiling_covered,
            &mut scored.mean_object_pixels,
        ] {
            *v /= n;
        }
        for v in scored.mean_iou_per_k.values_mut() {
            *v /= n;
        }
        report.push(scored);
    }
    let summary = serde_json::json!({
        "encoder": encoder.identity().label,
        "image_size": args.size,
        "patch_size": patch,
        "episodes_per_task": args.episodes,
        "seed": args.seed,
        "every": args.every,
        "k": args.k,
        "iters": args.iters,
        "kmeans_seed": args.kmeans_seed,
        "threshold": args.threshold,
        "tasks": report,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "object-mask IoU of the best K-means cluster (K in {:?}) per frame, {} ({}px frames, patch {patch}); episodes from seed {}",
        args.k,
        encoder.identity().label,
        args.size,
        args.seed
    );
    println!(
        "{:<14} {:>6} {:>8} {:>9} {:>9} {:>12} {:>14} {:>9}",
        "task",
        "frames",
        "skipped",
        "covered",
        "mean IoU",
        "patch ceil.",
        "ceil. covered",
        "obj. px"
    );
    for t in &report {
        println!(
            "{:<14} {:>6} {:>8} {:>8.1}% {:>9.3} {:>12.3} {:>13.1}% {:>9.1}",
            t.task,
            t.frames,
            t.skipped,
            100.0 * t.covered,
            t.mean_iou,
            t.mean_patch_ceiling,
            100.0 * t.ceiling_covered,
            t.mean_object_pixels
        );
    }
    Ok(())
}
