//! Eagle's processor and backbone against LeRobot 0.4.4's GR00T N1.5 pipeline, end to end,
//! on the fixtures of `tests/fixtures/eagle-processor/make_fixtures.py`: the prompt
//! (chat template, `str([instruction])`, image placeholders), left-padded token ids, pixel
//! values (one image at the tile size, two resized) and `backbone_features` of LeRobot's own
//! `Eagle2_5_VLForConditionalGeneration`, at tiles of 28 px (bf16 weights) and 42 px (f32),
//! with two images in one prompt.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use oflow_vl::EagleProcessor;
use safetensors::SafeTensors;

const INSTRUCTIONS: [&str; 2] = [
    "pick up the red block",
    "put it's Köln 日本 box\tin the \"bowl\"",
];

fn set(tile: usize) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("../../tests/fixtures/eagle-processor/tiny-{tile}"))
}

fn tensor(file: &Path, name: &str) -> (Vec<u8>, Vec<usize>) {
    let bytes = std::fs::read(file).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let view = st
        .tensor(name)
        .unwrap_or_else(|_| panic!("{name} in {}", file.display()));
    (view.data().to_vec(), view.shape().to_vec())
}

fn f32s(file: &Path, name: &str) -> (Vec<f32>, Vec<usize>) {
    let (data, shape) = tensor(file, name);
    let values = data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (values, shape)
}

fn i64s(file: &Path, name: &str) -> (Vec<i64>, Vec<usize>) {
    let (data, shape) = tensor(file, name);
    let values = data
        .chunks_exact(8)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    (values, shape)
}

fn camera(root: &Path, i: usize) -> png_file::Image {
    png_file::read_png(&root.join(format!("images/camera{i}.png")))
}

/// A PNG reader for the test only (oflow-vl does not depend on oflow-data).
mod png_file {
    use std::path::Path;

    pub struct Image {
        pub rgb: Vec<u8>,
        pub height: usize,
        pub width: usize,
    }

    pub fn read_png(path: &Path) -> Image {
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!(info.color_type, png::ColorType::Rgb, "{}", path.display());
        buf.truncate(info.buffer_size());
        Image {
            rgb: buf,
            height: info.height as usize,
            width: info.width as usize,
        }
    }
}

#[test]
fn token_ids_and_padding_equal_lerobots_collate() {
    for tile in [28, 42] {
        let root = set(tile);
        let processor = EagleProcessor::from_dir(&root.join("eagle")).unwrap();
        let expected = root.join("expected.safetensors");
        let batch = processor
            .batch(&[(INSTRUCTIONS[0], 2), (INSTRUCTIONS[1], 1)])
            .unwrap();
        let (ids, shape) = i64s(&expected, "input_ids");
        let (mask, _) = i64s(&expected, "attention_mask");
        assert_eq!(batch.shape.to_vec(), shape, "tile {tile}");
        assert_eq!(batch.input_ids, ids, "tile {tile}");
        assert_eq!(batch.attention_mask, mask, "tile {tile}");
        let single = processor.batch(&[(INSTRUCTIONS[0], 2)]).unwrap();
        assert_eq!(single.input_ids, i64s(&expected, "single_input_ids").0);
    }
}

#[test]
fn pixel_values_equal_lerobots_image_processor() {
    for tile in [28, 42] {
        let root = set(tile);
        let processor = EagleProcessor::from_dir(&root.join("eagle")).unwrap();
        let (want, shape) = f32s(&root.join("expected.safetensors"), "pixel_values");
        assert_eq!(shape, vec![3, 3, tile, tile]);
        let per_image = 3 * tile * tile;
        for i in 0..3 {
            let image = camera(&root, i);
            let got = processor
                .pixel_values(&image.rgb, image.height, image.width)
                .unwrap();
            let reference = &want[i * per_image..(i + 1) * per_image];
            let diff = got
                .iter()
                .zip(reference)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            eprintln!(
                "tile {tile}, camera {i} ({}×{}): max |oflow - LeRobot| = {diff:.2e}",
                image.height, image.width
            );
            assert!(diff == 0.0, "tile {tile}, camera {i}: {diff}");
        }
    }
}

#[test]
fn backbone_features_equal_lerobots_eagle_model() {
    let device = Device::flex();
    for tile in [28, 42] {
        let root = set(tile);
        let eagle = root.join("eagle");
        let processor = EagleProcessor::from_dir(&eagle).unwrap();
        let (_, backbone) =
            oflow_vl::load_groot_backbone(&root.join("groot"), &eagle, &device).unwrap();
        let mut pixels = Vec::new();
        for i in 0..3 {
            let image = camera(&root, i);
            pixels.extend(
                processor
                    .pixel_values(&image.rgb, image.height, image.width)
                    .unwrap(),
            );
        }
        let batch = processor
            .batch(&[(INSTRUCTIONS[0], 2), (INSTRUCTIONS[1], 1)])
            .unwrap();
        let [b, t] = batch.shape;
        let got = backbone
            .features(
                Tensor::<4>::from_data(TensorData::new(pixels, [3, 3, tile, tile]), &device),
                Tensor::<2, Int>::from_data(TensorData::new(batch.input_ids, [b, t]), &device),
                Tensor::<2, Int>::from_data(
                    TensorData::new(batch.attention_mask.clone(), [b, t]),
                    &device,
                ),
            )
            .unwrap();
        let (want, shape) = f32s(&root.join("expected.safetensors"), "backbone_features");
        assert_eq!(got.dims().to_vec(), shape);
        let d = shape[2];
        let got: Vec<f32> = got.into_data().try_to_vec().unwrap();
        let mut diff = 0.0f32;
        for (row, &real) in batch.attention_mask.iter().enumerate() {
            if real == 1 {
                for k in 0..d {
                    diff = diff.max((got[row * d + k] - want[row * d + k]).abs());
                }
            }
        }
        eprintln!("tile {tile}: max |oflow - LeRobot| on real tokens = {diff:.2e}");
        assert!(diff <= 1e-4, "tile {tile}: {diff}");
    }
}

#[test]
fn a_folder_without_a_chat_template_is_refused_by_file() {
    let tmp = tempfile::tempdir().unwrap();
    let eagle = set(28).join("eagle");
    for entry in std::fs::read_dir(&eagle).unwrap() {
        let path = entry.unwrap().path();
        if path.file_name().unwrap() != "chat_template.json" {
            std::fs::copy(&path, tmp.path().join(path.file_name().unwrap())).unwrap();
        }
    }
    let e = EagleProcessor::from_dir(tmp.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("chat_template.json") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn a_processor_config_naming_an_unknown_image_token_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let eagle = set(28).join("eagle");
    for entry in std::fs::read_dir(&eagle).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, tmp.path().join(path.file_name().unwrap())).unwrap();
    }
    let path = tmp.path().join("processor_config.json");
    let text = std::fs::read_to_string(&path).unwrap().replace(
        "\"image_token\": \"<IMG_CONTEXT>\"",
        "\"image_token\": \"<NOPE>\"",
    );
    std::fs::write(&path, text).unwrap();
    let e = EagleProcessor::from_dir(tmp.path())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("processor_config.json") && e.contains("<NOPE>"),
        "{e}"
    );
}

/// The policy's entry point, `GrootBackbone::encode` (images and instructions in), gives
/// LeRobot's `backbone_features` for the fixture's batch: two cameras with the first
/// instruction, one with the second.
#[test]
fn a_policys_backbone_encodes_images_and_instructions_as_lerobot() {
    let device = Device::flex();
    let root = set(28);
    let spec = oflow_vl::GrootBackboneSpec::of(&root.join("groot"), &root.join("eagle")).unwrap();
    assert!(
        spec.files
            .contains_key("checkpoint/model.safetensors.index.json")
    );
    assert!(
        spec.files
            .contains_key("checkpoint/model-00002-of-00002.safetensors")
    );
    assert!(spec.files.contains_key("eagle/vocab.json"));
    let backbone = oflow_vl::GrootBackbone::load(&spec, &device).unwrap();
    assert_eq!(backbone.width(), 20);
    let cameras: Vec<_> = (0..3).map(|i| camera(&root, i)).collect();
    let view = |i: usize| oflow_vl::RgbImage {
        rgb: &cameras[i].rgb,
        height: cameras[i].height,
        width: cameras[i].width,
    };
    let first = [view(0), view(1)];
    let second = [view(2)];
    let out = backbone
        .encode(
            &[
                (&first[..], INSTRUCTIONS[0]),
                (&second[..], INSTRUCTIONS[1]),
            ],
            &device,
        )
        .unwrap();
    let (want, shape) = f32s(&root.join("expected.safetensors"), "backbone_features");
    let (mask, _) = i64s(&root.join("expected.safetensors"), "attention_mask");
    assert_eq!(out.tokens.dims().to_vec(), shape);
    let got_mask: Vec<bool> = out.mask.into_data().try_to_vec().unwrap();
    assert_eq!(got_mask, mask.iter().map(|m| *m == 1).collect::<Vec<_>>());
    let got: Vec<f32> = out.tokens.into_data().try_to_vec().unwrap();
    let d = shape[2];
    let mut diff = 0.0f32;
    for (row, &real) in mask.iter().enumerate() {
        if real == 1 {
            for k in 0..d {
                diff = diff.max((got[row * d + k] - want[row * d + k]).abs());
            }
        }
    }
    assert!(diff <= 1e-4, "{diff}");
    assert_eq!(
        backbone.prompt_len(INSTRUCTIONS[0], 2).unwrap(),
        i64s(&root.join("expected.safetensors"), "single_input_ids").1[1]
    );
}

/// A backbone folder whose files differ from the recorded ones is refused by file, with
/// both hashes; a shard the record lacks, or one that went missing, too.
#[test]
fn a_backbone_whose_files_changed_is_refused_by_file() {
    let root = set(28);
    let tmp = tempfile::tempdir().unwrap();
    let (groot, eagle) = (tmp.path().join("groot"), tmp.path().join("eagle"));
    for (from, to) in [(root.join("groot"), &groot), (root.join("eagle"), &eagle)] {
        std::fs::create_dir_all(to).unwrap();
        for entry in std::fs::read_dir(from).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
        }
    }
    let spec = oflow_vl::GrootBackboneSpec::of(&groot, &eagle).unwrap();
    spec.verify().unwrap();
    let shard = groot.join("model-00002-of-00002.safetensors");
    let mut bytes = std::fs::read(&shard).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&shard, &bytes).unwrap();
    let err = oflow_vl::GrootBackbone::load(&spec, &Device::flex())
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model-00002-of-00002.safetensors")
            && err.contains(&spec.files["checkpoint/model-00002-of-00002.safetensors"]),
        "{err}"
    );
    bytes[last] ^= 1;
    std::fs::write(&shard, &bytes).unwrap();
    spec.verify().unwrap();
    let mut fewer = spec.clone();
    fewer.files.remove("eagle/merges.txt");
    let err = fewer.verify().unwrap_err().to_string();
    assert!(
        err.contains("merges.txt") && err.contains("not among"),
        "{err}"
    );
    std::fs::remove_file(eagle.join("merges.txt")).unwrap();
    let err = spec.verify().unwrap_err().to_string();
    assert!(
        err.contains("merges.txt") && err.contains("missing"),
        "{err}"
    );
}
