//! The frozen stand-in backbone: pooled image tokens + hashed instruction words.

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use oflow_nn::embedding::{SinusoidalConfig, grid_place_code};

use crate::VlError;

/// FNV-1a: stable across platforms and releases (unlike `DefaultHasher`), so a word maps to
/// the same table row everywhere.
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ *b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Settings of the stand-in (all frozen; `seed` fixes the projection and the word table).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StandInConfig {
    /// Output width, the action head's `backbone_embedding_dim` (default 2048, GR00T's).
    #[serde(default = "d_width")]
    pub width: usize,
    /// Width of the image encoder's patch tokens (default 768, DINOv2-B).
    #[serde(default = "d_encoder_dim")]
    pub encoder_dim: usize,
    /// Image tokens per side after average pooling (default 4: 16 image tokens).
    #[serde(default = "d_pool")]
    pub pool: usize,
    /// Word tokens per instruction (default 16). Shorter instructions are masked; longer ones
    /// are cut, so an instruction's words past this window are never read (the stage-II trainer
    /// refuses data whose instructions do not fit).
    #[serde(default = "d_max_words")]
    pub max_words: usize,
    /// Hash buckets of the word table (default 4096).
    #[serde(default = "d_buckets")]
    pub buckets: usize,
    /// Seed of the frozen projection and word table.
    #[serde(default)]
    pub seed: u64,
    /// Width of the fixed 2-D sinusoidal code of each image token's place on the pooled grid
    /// (a multiple of 4; default 0: none), projected to `width` by its own frozen matrix and
    /// added to the token. A VLM's image tokens carry where they are (its ViT's position
    /// embedding, the LLM's positions); a frozen encoder's need not (a masked-image-modelling
    /// ViT's patch tokens hold almost none, linearly), and a policy whose cross-attention reads
    /// a token's content but not its place cannot say where the object it found is.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub position_dim: usize,
    /// Width of the fixed sinusoidal code of each word's slot (its index in the instruction;
    /// even; default 0: none), projected to `width` by its own frozen matrix and added to the
    /// word's token. Without it the word tokens are a bag: "push the red block into the blue
    /// zone" and "push the blue block into the red zone" give the same tokens, and which color
    /// names the block must be found in the image. A language model's positions say it. The
    /// code of a slot does not depend on `max_words`, so a longer window keeps every slot's.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub word_position_dim: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn d_width() -> usize {
    2048
}
fn d_encoder_dim() -> usize {
    768
}
fn d_pool() -> usize {
    4
}
fn d_max_words() -> usize {
    16
}
fn d_buckets() -> usize {
    4096
}

impl Default for StandInConfig {
    fn default() -> Self {
        Self {
            width: d_width(),
            encoder_dim: d_encoder_dim(),
            pool: d_pool(),
            max_words: d_max_words(),
            buckets: d_buckets(),
            seed: 0,
            position_dim: 0,
            word_position_dim: 0,
        }
    }
}

/// Tokens for the action head.
#[derive(Debug, Clone)]
pub struct VlTokens {
    /// `[B, T, width]`.
    pub tokens: Tensor<3>,
    /// `[B, T]`, true for real tokens (padding words are false).
    pub mask: Tensor<2, Bool>,
}

/// The frozen stand-in.
#[derive(Debug, Clone)]
pub struct StandIn {
    config: StandInConfig,
    /// `[encoder_dim, width]`, `N(0, 1/encoder_dim)`.
    projection: Tensor<2>,
    /// `[buckets, width]`, `N(0, 1)`.
    words: Tensor<2>,
    /// `[pool², width]`: each pooled image token's projected place code (`position_dim > 0`).
    places: Option<Tensor<2>>,
    /// `[max_words, width]`: each word slot's projected code (`word_position_dim > 0`).
    slots: Option<Tensor<2>>,
}

/// Lower-cased alphanumeric words of an instruction.
pub fn words(instruction: &str) -> Vec<String> {
    instruction
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(|w| w.to_lowercase())
        .collect()
}

impl StandIn {
    /// Build the frozen tables for `config`.
    pub fn new(config: StandInConfig, device: &Device) -> Self {
        let mut init = oflow_nn::init::SeededInit::new(config.seed);
        let projection = init
            .normal(
                [config.encoder_dim, config.width],
                1.0 / (config.encoder_dim as f32).sqrt(),
                device,
            )
            .val();
        let words = init
            .normal([config.buckets, config.width], 1.0, device)
            .val();
        // Drawn after the word table, so configs without a place code keep their tables.
        let cells = config.pool * config.pool;
        let places = (config.position_dim >= 4).then(|| {
            // Whole sin/cos pairs per axis only; `encode` refuses other widths by name.
            let width = config.position_dim / 4 * 4;
            let code = Tensor::<2>::from_data(
                TensorData::new(
                    grid_place_code(config.pool, config.pool, width, 1.0),
                    [cells, width],
                ),
                device,
            );
            // Entries N(0, 2/position_dim): the code's entries have mean square 1/2, so each
            // output coordinate has unit variance, like a unit-variance image token's.
            let matrix = init
                .normal(
                    [width, config.width],
                    (2.0 / config.position_dim as f32).sqrt(),
                    device,
                )
                .val();
            code.matmul(matrix)
        });
        // Drawn last, so configs without a word code keep every other table.
        let slots = (config.word_position_dim >= 2).then(|| {
            let width = config.word_position_dim / 2 * 2;
            let index: Vec<f32> = (0..config.max_words).map(|s| s as f32).collect();
            // The transformer's code of an integer position (sines, then cosines).
            let code = SinusoidalConfig {
                dim: width,
                max_period: 10000.0,
                cos_first: false,
                freq_shift: 0.0,
            }
            .features(&index, device);
            // Entries of mean square 1/2, as the place code's: unit-variance outputs.
            let matrix = init
                .normal([width, config.width], (2.0 / width as f32).sqrt(), device)
                .val();
            code.matmul(matrix)
        });
        Self {
            config,
            projection,
            words,
            places,
            slots,
        }
    }

    /// The settings.
    pub fn config(&self) -> &StandInConfig {
        &self.config
    }

    /// Tokens per sample: `pool² + max_words`.
    pub fn tokens_per_sample(&self) -> usize {
        self.config.pool * self.config.pool + self.config.max_words
    }

    /// ψ for a batch of frames and their instructions.
    ///
    /// # Shapes
    /// `patches`: `[B, rows·cols, encoder_dim]` over a `grid = [rows, cols]` patch grid whose
    /// sides are multiples of `pool` → tokens `[B, pool² + max_words, width]`.
    pub fn encode(
        &self,
        patches: Tensor<3>,
        grid: [usize; 2],
        instructions: &[&str],
    ) -> Result<VlTokens, VlError> {
        let [b, l, d] = patches.dims();
        let (p, c) = (self.config.pool, &self.config);
        let [rows, cols] = grid;
        if d != c.encoder_dim
            || l != rows * cols
            || rows % p != 0
            || cols % p != 0
            || instructions.len() != b
            || !c.position_dim.is_multiple_of(4)
            || !c.word_position_dim.is_multiple_of(2)
        {
            return Err(VlError::Shape(format!(
                "patches [{b}, {l}, {d}] on a {rows}x{cols} grid with {} instructions: expected width {}, \
                 rows·cols tokens, sides divisible by pool = {p}, one instruction per frame, position_dim = {} a multiple of 4, word_position_dim = {} even",
                instructions.len(),
                c.encoder_dim,
                c.position_dim,
                c.word_position_dim
            )));
        }
        let device = patches.device();
        let (bh, bw) = (rows / p, cols / p);
        let pooled = patches
            .reshape([b, p, bh, p, bw, d])
            .mean_dim(4)
            .mean_dim(2)
            .reshape([b, p * p, d]);
        let image = pooled.matmul(
            self.projection
                .clone()
                .unsqueeze_dim::<3>(0)
                .expand([b, d, c.width]),
        );
        let image = match &self.places {
            Some(places) => image + places.clone().unsqueeze_dim::<3>(0),
            None => image,
        };

        let t = p * p + c.max_words;
        let mut ids = Vec::with_capacity(b * c.max_words);
        let mut real = Vec::with_capacity(b * t);
        let mut keep = Vec::with_capacity(b * c.max_words);
        for text in instructions {
            let w = words(text);
            real.extend(std::iter::repeat_n(true, p * p));
            for slot in 0..c.max_words {
                let word = w.get(slot);
                ids.push(word.map_or(0, |w| (fnv1a(w.as_bytes()) % c.buckets as u64) as i64));
                real.push(word.is_some());
                keep.push(if word.is_some() { 1.0f32 } else { 0.0 });
            }
        }
        let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [b * c.max_words]), &device);
        // Empty word slots are zeroed as well as masked, so they carry nothing either way.
        let keep = Tensor::<3>::from_data(TensorData::new(keep, [b, c.max_words, 1]), &device);
        let word_tokens = self
            .words
            .clone()
            .select(0, ids)
            .reshape([b, c.max_words, c.width]);
        let word_tokens = match &self.slots {
            Some(slots) => word_tokens + slots.clone().unsqueeze_dim::<3>(0),
            None => word_tokens,
        } * keep;
        let tokens = Tensor::cat(vec![image, word_tokens], 1);
        let mask = Tensor::<2, Bool>::from_data(TensorData::new(real, [b, t]), &device);
        Ok(VlTokens { tokens, mask })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn small() -> StandInConfig {
        StandInConfig {
            width: 16,
            encoder_dim: 4,
            pool: 2,
            max_words: 3,
            buckets: 64,
            seed: 1,
            position_dim: 0,
            word_position_dim: 0,
        }
    }

    #[test]
    fn place_code_tells_image_tokens_apart_and_keeps_the_tables() {
        let device = Device::flex();
        let placed = StandIn::new(
            StandInConfig {
                position_dim: 8,
                ..small()
            },
            &device,
        );
        let plain = StandIn::new(small(), &device);
        let v = |t: &Tensor<2>| t.clone().into_data().try_to_vec::<f32>().unwrap();
        // The place code is drawn after the other tables: adding it changes neither.
        assert_eq!(v(&placed.projection), v(&plain.projection));
        assert_eq!(v(&placed.words), v(&plain.words));
        // Uniform patches: without a code every image token is the same, with one none is.
        let patches = Tensor::<3>::ones([1, 16, 4], &device);
        let tokens = |vl: &StandIn| -> Vec<f32> {
            vl.encode(patches.clone(), [4, 4], &["x"])
                .unwrap()
                .tokens
                .into_data()
                .try_to_vec()
                .unwrap()
        };
        let (a, b) = (tokens(&plain), tokens(&placed));
        for t in 1..4 {
            assert_eq!(a[t * 16..(t + 1) * 16], a[..16]);
            for u in 0..t {
                let differ = (0..16).any(|k| (b[t * 16 + k] - b[u * 16 + k]).abs() > 1e-4);
                assert!(differ, "tokens {t} and {u} share a place code");
            }
        }
        // The code itself: token 1 of a 2×2 grid is row 0 (x = 0.25), column 1 (x = 0.75).
        let pi = std::f64::consts::PI;
        let expect: Vec<f32> = [0.25f64, 0.75]
            .iter()
            .flat_map(|x| {
                [
                    (pi * x).sin(),
                    (pi * x).cos(),
                    (2.0 * pi * x).sin(),
                    (2.0 * pi * x).cos(),
                ]
            })
            .map(|v| v as f32)
            .collect();
        assert_eq!(grid_place_code(2, 2, 8, 1.0)[8..16], expect[..]);
        // Word tokens are untouched by the code.
        assert_eq!(a[64..], b[64..]);
        let bad = StandIn::new(
            StandInConfig {
                position_dim: 6,
                ..small()
            },
            &device,
        );
        let err = bad.encode(patches, [4, 4], &["x"]).unwrap_err().to_string();
        assert!(err.contains("position_dim = 6"), "{err}");
    }

    #[test]
    fn pools_patches_and_hashes_words() {
        let device = Device::flex();
        let vl = StandIn::new(small(), &device);
        // A 4×4 grid whose top-left 2×2 block is ones, the rest zeros.
        let mut data = vec![0f32; 16 * 4];
        for (r, c) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            for j in 0..4 {
                data[(r * 4 + c) * 4 + j] = 1.0;
            }
        }
        let patches = Tensor::<3>::from_data(TensorData::new(data, [1, 16, 4]), &device);
        let out = vl
            .encode(patches, [4, 4], &["Pick the RED block!"])
            .unwrap();
        assert_eq!(out.tokens.dims(), [1, 7, 16]);
        let tokens: Vec<f32> = out.tokens.clone().into_data().try_to_vec().unwrap();
        // Pooled token 0 is the projection of ones; tokens 1..3 pool zeros.
        let ones = vl
            .projection
            .clone()
            .sum_dim(0)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for (a, b) in tokens[..16].iter().zip(&ones) {
            assert!((a - b).abs() < 1e-5);
        }
        assert!(tokens[16..64].iter().all(|v| *v == 0.0));
        let mask: Vec<bool> = out.mask.into_data().try_to_vec().unwrap();
        assert_eq!(mask, vec![true; 7], "three words fill the three slots");
        // Same words, same tokens; case and punctuation do not matter; words are cut at max_words.
        let again = vl
            .encode(
                Tensor::zeros([1, 16, 4], &device),
                [4, 4],
                &["pick THE red"],
            )
            .unwrap();
        let again: Vec<f32> = again.tokens.into_data().try_to_vec().unwrap();
        assert_eq!(&again[64..], &tokens[64..]);
        assert_eq!(
            words("Pick the RED block!"),
            ["pick", "the", "red", "block"]
        );
    }

    #[test]
    fn short_instructions_are_masked_and_zeroed() {
        let device = Device::flex();
        let vl = StandIn::new(small(), &device);
        let patches = Tensor::<3>::random([2, 16, 4], Distribution::Normal(0.0, 1.0), &device);
        let out = vl
            .encode(patches, [4, 4], &["push", "open the drawer"])
            .unwrap();
        let mask: Vec<bool> = out.mask.into_data().try_to_vec().unwrap();
        assert_eq!(&mask[..7], &[true, true, true, true, true, false, false]);
        assert_eq!(&mask[7..], &[true; 7]);
        let tokens: Vec<f32> = out.tokens.into_data().try_to_vec().unwrap();
        assert!(tokens[5 * 16..7 * 16].iter().all(|v| *v == 0.0));
        let err = vl
            .encode(Tensor::zeros([1, 9, 4], &device), [3, 3], &["x"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("pool = 2"), "{err}");
    }

    #[test]
    fn word_slot_code_orders_the_words_and_keeps_the_tables() {
        let device = Device::flex();
        let coded = |max_words| {
            StandIn::new(
                StandInConfig {
                    word_position_dim: 6,
                    max_words,
                    ..small()
                },
                &device,
            )
        };
        let (plain, ordered) = (StandIn::new(small(), &device), coded(3));
        let v = |t: &Tensor<2>| t.clone().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(v(&ordered.projection), v(&plain.projection));
        assert_eq!(v(&ordered.words), v(&plain.words));
        let words_of = |vl: &StandIn, text: &str| -> Vec<f32> {
            let out = vl
                .encode(Tensor::zeros([1, 16, 4], &device), [4, 4], &[text])
                .unwrap();
            out.tokens.into_data().try_to_vec::<f32>().unwrap()[64..].to_vec()
        };
        // Without the code, swapping two words swaps their tokens: the bag is the same.
        let (a, b) = (
            words_of(&plain, "red to blue"),
            words_of(&plain, "blue to red"),
        );
        assert_eq!(a[..16], b[32..]);
        // With it, "red" in slot 0 is another token than "red" in slot 2.
        let (a, b) = (
            words_of(&ordered, "red to blue"),
            words_of(&ordered, "blue to red"),
        );
        assert!((0..16).any(|k| (a[k] - b[32 + k]).abs() > 1e-3));
        // Each slot adds its code: slot 0's is sin 0 = 0, cos 0 = 1 through the matrix.
        let slots = v(ordered.slots.as_ref().unwrap());
        for k in 0..16 {
            let plain_word = words_of(&plain, "red to blue")[k];
            assert!((a[k] - plain_word - slots[k]).abs() < 1e-5);
        }
        // Empty slots stay zero, and a longer window keeps every slot's code.
        let short = words_of(&ordered, "red");
        assert!(short[16..].iter().all(|x| *x == 0.0));
        let longer = v(coded(5).slots.as_ref().unwrap());
        assert_eq!(longer[..48], slots[..]);
        let odd = StandIn::new(
            StandInConfig {
                word_position_dim: 3,
                ..small()
            },
            &device,
        );
        let err = odd
            .encode(Tensor::zeros([1, 16, 4], &device), [4, 4], &["x"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("word_position_dim = 3"), "{err}");
    }

    #[test]
    fn tables_depend_only_on_the_seed() {
        let device = Device::flex();
        let a = StandIn::new(small(), &device);
        let b = StandIn::new(small(), &device);
        let c = StandIn::new(StandInConfig { seed: 2, ..small() }, &device);
        let v = |s: &StandIn| s.words.clone().into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(v(&a), v(&b));
        assert_ne!(v(&a), v(&c));
    }
}
