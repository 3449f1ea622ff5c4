//! GR00T N1.5's backbone at its real sizes (SigLIP-so400m at 224 px, Qwen3-1.7B cut to 12
//! layers, features 2048 wide) with random weights on the CPU backend (`flex`): the time
//! of one camera frame's features (the tower on one image, then the decoder on a prompt of
//! 256 image tokens and 40 text tokens), each part apart; GR00T N1.5's action head (its
//! published sizes) conditioned on those features and sampling one 16-step chunk (4 Euler
//! steps); a whole chunk from a frame (features, then the head); the process's peak
//! memory; loading those weights from a GR00T-layout checkpoint written in bf16 (three shards
//! and an index, as published), in a fresh process so that its peak memory is the loader's;
//! and one frame's features computed in bf16 (the same weights cast).
//! Run with `cargo xtask bench vl` (release build). `--reps N` sets the timed runs (default 3,
//! after one warm-up); `--no-checkpoint` skips writing and loading the 2.7 GB checkpoint.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::store::{
    BurnToPyTorchAdapter, FloatCastAdapter, ModuleAdapter, ModuleSnapshot, SafetensorsStore,
};
use burn::tensor::{Bool, DType, Device, Distribution, Int, Tensor, TensorData};
use oflow_action_expert::ActionHeadConfig;
use oflow_nn::bench::median_time;
use oflow_vl::{EagleBackbone, EagleConfig};

/// Write `module` as one bf16 shard with PyTorch layouts under `prefix`; returns its keys.
fn write_shard<M: ModuleSnapshot>(module: &M, prefix: &str, path: &Path) -> Vec<String> {
    let mut store = SafetensorsStore::from_file(path)
        .with_to_adapter(BurnToPyTorchAdapter.chain(FloatCastAdapter::to(DType::BF16)))
        .with_key_remapping("^(.+)$", format!("{prefix}$1"))
        .metadata("format", "pt");
    module.save_into(&mut store).expect("writing a shard");
    let file = std::fs::File::open(path).expect("reading the shard back");
    let mut header = [0u8; 8];
    std::io::Read::read_exact(&mut &file, &mut header).expect("a safetensors header");
    let len = u64::from_le_bytes(header) as usize;
    let mut json = vec![0u8; len];
    std::io::Read::read_exact(&mut &file, &mut json).expect("a safetensors header");
    let value: serde_json::Value = serde_json::from_slice(&json).expect("a JSON header");
    value
        .as_object()
        .expect("a JSON object")
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect()
}

/// Write `backbone` into `dir` as GR00T N1.5 publishes it: bf16 shards with
/// `model.safetensors.index.json`, tensors under `backbone.eagle_model.`.
fn write_checkpoint(backbone: &EagleBackbone, dir: &Path) -> u64 {
    std::fs::create_dir_all(dir).expect("a checkpoint folder");
    let shards = [
        "model-00001-of-00003.safetensors",
        "model-00002-of-00003.safetensors",
        "model-00003-of-00003.safetensors",
    ];
    let mut weight_map = serde_json::Map::new();
    let mut record = |keys: Vec<String>, shard: &str| {
        for key in keys {
            weight_map.insert(key, shard.into());
        }
    };
    record(
        write_shard(
            &backbone.vision_model,
            "backbone.eagle_model.vision_model.vision_model.",
            &dir.join(shards[0]),
        ),
        shards[0],
    );
    record(
        write_shard(
            &backbone.connector,
            "backbone.eagle_model.",
            &dir.join(shards[1]),
        ),
        shards[1],
    );
    record(
        write_shard(
            &backbone.language_model,
            "backbone.eagle_model.language_model.model.",
            &dir.join(shards[2]),
        ),
        shards[2],
    );
    let index = serde_json::json!({ "metadata": {}, "weight_map": weight_map });
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        serde_json::to_string_pretty(&index).unwrap(),
    )
    .expect("writing the index");
    shards
        .iter()
        .map(|s| std::fs::metadata(dir.join(s)).map(|m| m.len()).unwrap_or(0))
        .sum()
}

/// The child process: load the checkpoint in `dir`, compute one frame, report.
fn load_only(dir: &Path) {
    let device = Device::flex();
    let config = EagleConfig::groot_n1_5();
    let files = oflow_vl::weights::checkpoint_files(dir).expect("the checkpoint's shards");
    let start = Instant::now();
    let backbone = oflow_vl::load_eagle(&config, &files, "backbone.", &device)
        .expect("loading the checkpoint");
    let load_s = start.elapsed().as_secs_f64();
    let after_load = peak_rss_gib().unwrap_or(f64::NAN);
    let (image, ids, mask) = frame_inputs(&config, &device);
    let start = Instant::now();
    let _: f32 = backbone
        .features(image, ids, mask)
        .unwrap()
        .sum()
        .into_scalar();
    let frame_s = start.elapsed().as_secs_f64();
    println!(
        "LOADED {load_s:.2} {after_load:.3} {frame_s:.2} {:.3}",
        peak_rss_gib().unwrap_or(f64::NAN)
    );
}

/// One frame's inputs: a 224 × 224 image and a prompt of 256 image tokens and 40 text tokens.
fn frame_inputs(
    config: &EagleConfig,
    device: &Device,
) -> (Tensor<4>, Tensor<2, Int>, Tensor<2, Int>) {
    let text_tokens = 40;
    let tokens = 256 + text_tokens;
    let image = Tensor::<4>::random([1, 3, 224, 224], Distribution::Normal(0.0, 1.0), device);
    let mut ids: Vec<i64> = (0..text_tokens as i64).map(|i| 1000 + i).collect();
    ids.splice(8..8, std::iter::repeat_n(config.image_token_index, 256));
    let input_ids = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, tokens]), device);
    let mask = Tensor::<2, Int>::ones([1, tokens], device);
    (image, input_ids, mask)
}

/// The process's peak resident memory (`VmHWM`), in GiB.
fn peak_rss_gib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / (1024.0 * 1024.0))
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--load-only") {
        load_only(Path::new(&args[i + 1]));
        return;
    }
    let reps = args
        .iter()
        .position(|a| a == "--reps")
        .and_then(|i| args.get(i + 1))
        .and_then(|r| r.parse().ok())
        .unwrap_or(3);
    let device = Device::flex();
    let config = EagleConfig::groot_n1_5();
    let start = Instant::now();
    let backbone = config.init(&device);
    let init_s = start.elapsed().as_secs_f64();
    let parameters = |n: usize| n as f64 / 1e9;
    let counts = [
        ("SigLIP tower", backbone.vision_model.num_params()),
        ("mlp1", backbone.connector.num_params()),
        ("Qwen3, 12 layers", backbone.language_model.num_params()),
    ];

    let (image, input_ids, mask) = frame_inputs(&config, &device);
    let tokens = input_ids.dims()[1];

    let tower_s = median_time(reps, || {
        let _: f32 = backbone
            .vision_model
            .forward(image.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    let embeddings =
        Tensor::<3>::random([1, tokens, 2048], Distribution::Normal(0.0, 1.0), &device);
    let decoder_s = median_time(reps, || {
        let _: f32 = backbone
            .language_model
            .forward_embeddings(embeddings.clone(), mask.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    let frame_s = median_time(reps, || {
        let _: f32 = backbone
            .features(image.clone(), input_ids.clone(), mask.clone())
            .unwrap()
            .sum()
            .into_scalar();
    });
    let head_config = ActionHeadConfig::gr00t_n15();
    let head = head_config.init(0, &device).unwrap();
    let state = Tensor::<3>::zeros([1, 1, head_config.max_state_dim], &device);
    let embodiment = Tensor::<1, Int>::zeros([1], &device);
    let noise = Tensor::<3>::random(
        [1, head_config.action_horizon, head_config.action_dim],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let chunk = |features: Tensor<3>| -> f32 {
        let real =
            Tensor::<2, Bool>::from_data(TensorData::new(vec![true; tokens], [1, tokens]), &device);
        let cond = head
            .condition(
                features,
                Some(real),
                state.clone(),
                embodiment.clone(),
                None,
            )
            .unwrap();
        head.sample(noise.clone(), &cond)
            .unwrap()
            .sum()
            .into_scalar()
    };
    let features = backbone
        .features(image.clone(), input_ids.clone(), mask.clone())
        .unwrap();
    let head_s = median_time(reps, || {
        let _ = chunk(features.clone());
    });
    let policy_s = median_time(reps, || {
        let _ = chunk(
            backbone
                .features(image.clone(), input_ids.clone(), mask.clone())
                .unwrap(),
        );
    });
    println!(
        "GR00T N1.5 backbone, random weights, f32, flex CPU backend, median of {reps} after a warm-up"
    );
    for (name, n) in counts {
        println!("  {name:<18} {:.3} B parameters", parameters(n));
    }
    println!("  init (random weights)         {init_s:8.2} s");
    println!("  SigLIP tower, one 224 image   {tower_s:8.2} s");
    println!("  Qwen3 decoder, {tokens} tokens     {decoder_s:8.2} s");
    println!("  features of one frame (all)   {frame_s:8.2} s");
    println!(
        "  action head ({:.3} B), one chunk {head_s:8.3} s",
        parameters(head.num_params())
    );
    println!("  policy chunk: features + head {policy_s:8.2} s");
    if let Some(gib) = peak_rss_gib() {
        println!("  peak resident memory          {gib:8.2} GiB");
    }
    drop(head);

    if !args.iter().any(|a| a == "--no-checkpoint") {
        let dir: PathBuf =
            std::env::temp_dir().join(format!("oflow-bench-groot-{}", std::process::id()));
        let start = Instant::now();
        let bytes = write_checkpoint(&backbone, &dir);
        let write_s = start.elapsed().as_secs_f64();
        // A fresh process, so its peak memory is the loader's alone.
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--load-only", dir.to_str().unwrap()])
            .output()
            .expect("running the loader");
        let _ = std::fs::remove_dir_all(&dir);
        let text = String::from_utf8_lossy(&out.stdout);
        let Some(line) = text.lines().find(|l| l.starts_with("LOADED ")) else {
            panic!(
                "the loader failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let v: Vec<f64> = line[7..].split(' ').map(|x| x.parse().unwrap()).collect();
        println!(
            "  bf16 checkpoint, 3 shards     {:8.2} GB (written in {write_s:.1} s)",
            bytes as f64 / 1e9
        );
        println!(
            "  load it in a fresh process    {:8.2} s, peak {:.2} GiB",
            v[0], v[1]
        );
        println!(
            "  then one frame                {:8.2} s, peak {:.2} GiB",
            v[2], v[3]
        );
    }

    // bf16 compute: the same weights cast, one frame (the flex backend computes bf16 on the
    // CPU without native bf16 matmul units, so this measures whether it pays here).
    let reference = features;
    let backbone = backbone.to_dtype(DType::BF16);
    let bf16_s = median_time(reps, || {
        let _: f32 = backbone
            .features(image.clone(), input_ids.clone(), mask.clone())
            .unwrap()
            .cast(DType::F32)
            .sum()
            .into_scalar();
    });
    let got = backbone
        .features(image.clone(), input_ids.clone(), mask.clone())
        .unwrap()
        .cast(DType::F32);
    let scale: f32 = reference.clone().abs().max().into_scalar();
    let error: f32 = (got - reference).abs().max().into_scalar();
    println!(
        "  features of one frame, bf16   {bf16_s:8.2} s (max abs difference from f32 {error:.3}, features up to {scale:.2})"
    );
}
