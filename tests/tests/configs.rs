//! Every committed stage-I config parses into the library types, and the paper config is the
//! paper's model.

use burn::module::Module;
use burn::tensor::Device;
use oflow_foresight::{DiffusionForcing, ForesightConfig};
use oflow_trainer::TrainSettings;

fn section<T: serde::de::DeserializeOwned>(file: &str, key: &str) -> T {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let value: toml::Value = toml::from_str(&text).unwrap_or_else(|e| panic!("{file}: {e}"));
    value[key]
        .clone()
        .try_into()
        .unwrap_or_else(|e| panic!("{file} [{key}]: {e}"))
}

#[test]
fn stage1_configs_parse_and_validate() {
    for file in ["smoke.toml", "sim.toml", "paper.toml", "metaworld.toml"] {
        let model: ForesightConfig = section(file, "model");
        model.validate().unwrap_or_else(|e| panic!("{file}: {e}"));
        let train: TrainSettings = section(file, "train");
        assert!(train.steps > 0 && train.tube_frames >= 2, "{file}");
        let objective: DiffusionForcing = section(file, "objective");
        assert!(objective.clean_history < train.tube_frames, "{file}");
        assert!(
            train.ema_decay.is_none_or(|d| (0.0..1.0).contains(&d)),
            "{file}"
        );
    }
}

#[test]
fn paper_config_is_the_paper_model() {
    let model: ForesightConfig = section("paper.toml", "model");
    assert_eq!(model, ForesightConfig::paper());
    let params = model.init(&Device::flex()).unwrap().num_params();
    // 130.7 M (FAR-B's size); the paper rounds its foresight model to "about 0.2B".
    assert_eq!(params, 130_692_096, "{params}");
    let train: TrainSettings = section("paper.toml", "train");
    assert_eq!(
        (train.tube_frames, train.lr, train.weight_decay, train.steps),
        (10, 1e-4, 0.0, 100_000)
    );
}

#[test]
fn stage2_configs_parse_and_fit_their_variants() {
    use oflow_trainer::stage2::{PolicyTemplate, PolicyTrainSettings};
    for file in [
        "tiny-policy.toml",
        "demo-policy.toml",
        "base-policy.toml",
        "base-policy-continue.toml",
        "metaworld-policy.toml",
    ] {
        let policy: PolicyTemplate = section(file, "policy");
        policy
            .head
            .validate()
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            policy.head.objects, None,
            "{file}: the variant sets the object branch"
        );
        let train: PolicyTrainSettings = section(file, "train");
        assert!(train.steps > 0 && train.batch_size > 0, "{file}");
        assert_eq!(train.betas, [0.95, 0.999], "{file}: GR00T's AdamW betas");
    }
    for file in ["tiny.toml", "tiny-dinov2.toml", "demo.toml"] {
        let model: ForesightConfig = section(file, "model");
        model.validate().unwrap_or_else(|e| panic!("{file}: {e}"));
    }
}

/// The stand-in reads an instruction's first `max_words` words: every simulator config's
/// window holds every task's whole instruction (12 words cut `conveyor-pick`'s zone color).
#[test]
fn simulator_policy_configs_read_whole_instructions() {
    use oflow_sim::{Env, EnvConfig, Task};
    use oflow_trainer::stage2::PolicyTemplate;
    let longest = Task::ALL
        .iter()
        .flat_map(|&task| (0..20).map(move |seed| (task, seed)))
        .map(|(task, seed)| {
            let text = Env::new(EnvConfig::new(task, seed))
                .unwrap()
                .observation()
                .instruction;
            (oflow_vl::words(&text).len(), text)
        })
        .max()
        .unwrap();
    assert_eq!(longest.0, 14, "{}", longest.1);
    for file in [
        "tiny-policy.toml",
        "demo-policy.toml",
        "base-policy.toml",
        "base-policy-continue.toml",
    ] {
        let policy: PolicyTemplate = section(file, "policy");
        assert!(
            policy.vl.max_words >= longest.0,
            "{file}: vl.max_words = {} cuts \"{}\"",
            policy.vl.max_words,
            longest.1
        );
    }
}

#[test]
fn stage0_configs_parse_and_describe_a_dinov2() {
    use oflow_trainer::stage0::{EncoderArch, EncoderTrainSettings, MaskedImageModelling};
    for file in ["tiny-encoder.toml", "encoder.toml"] {
        let model: EncoderArch = section(file, "model");
        let dinov2 = model.dinov2().unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            dinov2.trained_grid(),
            8,
            "{file}: 112-px frames in 14-px patches"
        );
        let train: EncoderTrainSettings = section(file, "train");
        assert!(train.steps > 0 && train.batch_size > 0, "{file}");
        let objective: MaskedImageModelling = section(file, "objective");
        assert!((0.0..1.0).contains(&objective.mask_ratio), "{file}");
    }
}

/// Check a file shipped under the repository (`file`, relative to the workspace): at most
/// 20 MB, SHA-256 `sha`, and `doc` states that hash. Returns its path.
fn assert_shipped(file: &str, sha: &str, doc: &str, retrain: &str) -> std::path::PathBuf {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let path = root.join(file);
    let bytes = std::fs::read(&path).unwrap();
    assert!(bytes.len() <= 20 << 20, "{} bytes: over 20 MB", bytes.len());
    let actual = oflow_core::artifact::sha256_bytes(&bytes);
    assert_eq!(
        actual,
        sha,
        "{} changed: retrain it with {retrain} and update its hash in {doc} and here",
        path.display()
    );
    let text = std::fs::read_to_string(root.join(doc)).unwrap();
    assert!(
        text.contains(&actual),
        "{doc} does not state the SHA-256 {actual}"
    );
    path
}

/// The SHA-256 of `configs/encoders/sim-mim/model.safetensors`, also stated in
/// docs/ENCODER.md. Retraining the encoder (e.g. after a renderer change) changes both.
const SHIPPED_ENCODER_SHA256: &str =
    "c02838b4786c2d485fc1466d7d206c12348fe755782f3fb914ffd92c5421a9fe";

#[test]
fn the_shipped_encoder_is_the_documented_file_and_loads_as_dinov2() {
    use oflow_encoder::{EncoderSpec, ImageEncoder, RgbRef};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    assert_shipped(
        "configs/encoders/sim-mim/model.safetensors",
        SHIPPED_ENCODER_SHA256,
        "docs/ENCODER.md",
        "the command in docs/ENCODER.md",
    );
    // Through the same [encoder] path as DINOv2-B: 112-px frames give 8x8 tokens of width 64.
    let spec = EncoderSpec::from_file(&root.join("configs/encoders/sim-mim.toml")).unwrap();
    let device = Device::flex();
    let encoder = ImageEncoder::from_spec(&spec, &device).unwrap();
    let frame = vec![120u8; 112 * 112 * 3];
    let pixels = encoder
        .pixels(
            &[RgbRef {
                width: 112,
                height: 112,
                data: &frame,
            }],
            &device,
        )
        .unwrap();
    let tokens = encoder.patch_tokens(pixels).unwrap();
    assert_eq!(tokens.dims(), [1, 64, 64]);
}

/// The SHA-256 of `configs/policies/sim-plain-base.safetensors`, also stated in docs/POLICY.md.
/// Retraining the base (`cargo xtask train-base --install`) changes both.
const SHIPPED_BASE_SHA256: &str =
    "586dc87b8f53c1b3b7f033a4d330d046a72b92ebdd5138ee2c2279d94739fc3d";

#[test]
fn the_shipped_base_is_the_documented_file_and_reads_the_shipped_encoder() {
    use oflow_policy::{LoadOptions, Policy, Variant};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let file = assert_shipped(
        "configs/policies/sim-plain-base.safetensors",
        SHIPPED_BASE_SHA256,
        "docs/POLICY.md",
        "`cargo xtask train-base --install`",
    );
    // The demo fine-tunes it with demo-policy.toml: the inputs it learned in its last phases
    // must be the same; its first two phases read the same inputs without the word slot code.
    let demo: toml::Value = section("demo-policy.toml", "policy");
    for file in [
        "base-policy-words.toml",
        "base-policy-words-anneal.toml",
        "base-policy-dagger.toml",
    ] {
        let phase: toml::Value = section(file, "policy");
        assert_eq!(
            phase, demo,
            "configs/{file} and configs/demo-policy.toml: [policy] differs"
        );
    }
    let mut without_code = demo.clone();
    let code = without_code["vl"]
        .as_table_mut()
        .unwrap()
        .remove("word_position_dim");
    assert_eq!(code.and_then(|c| c.as_integer()), Some(16));
    for file in ["base-policy.toml", "base-policy-continue.toml"] {
        let phase: toml::Value = section(file, "policy");
        assert_eq!(
            phase, without_code,
            "configs/{file} and configs/demo-policy.toml: [policy] differs in more than vl.word_position_dim"
        );
    }
    // Its encoder path is relative to the file, so it loads from any checkout and current
    // folder; loading rebuilds that encoder and checks it is the one the base was trained on.
    let policy = Policy::load(&file, &LoadOptions::default(), &Device::flex()).unwrap();
    assert_eq!(policy.spec().variant, Variant::Plain);
    // The stage-0 encoder takes pixels as they are (no resize, no crop): a server must ask
    // clients for the training size, not DINOv2's 224 crop.
    assert_eq!(policy.image_size(), Some([112, 112]));
    let shipped_encoder =
        oflow_encoder::EncoderSpec::from_file(&root.join("configs/encoders/sim-mim.toml")).unwrap();
    let mut demo_encoder: oflow_encoder::EncoderSpec = section("demo.toml", "encoder");
    demo_encoder.resolve_paths(&root.join("configs"));
    assert_eq!(
        demo_encoder, shipped_encoder,
        "configs/demo.toml reads another encoder than the base"
    );
    assert_eq!(
        policy.encoder().identity().digest(),
        oflow_encoder::ImageEncoder::from_spec(&shipped_encoder, &Device::flex())
            .unwrap()
            .identity()
            .digest()
    );
}
