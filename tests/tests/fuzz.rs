//! Structure-aware fuzzing on the stable toolchain: each harness mutates committed valid files
//! (byte-level and JSON/TOML-aware mutations, rewritten length fields) and feeds them to one
//! of oflow's parsers. A case fails if it panics, runs over 10 s, or asks for one allocation
//! over 256 MiB (a counting allocator refuses it, which aborts the test loudly). Files under
//! `tests/fixtures/fuzz/<harness>/` are run first as regression cases.
//!
//! `cargo test` runs a short pass of a fixed number of cases per harness (the same cases on
//! every machine); `cargo xtask fuzz --minutes N` runs every harness for N minutes, side by side
//! (`OFLOW_FUZZ_SECONDS`) and prints the case counts. The largest-allocation figure printed is
//! the whole test binary's so far (harnesses run side by side). `OFLOW_FUZZ_SHARD=K` starts a
//! harness on another random stream, so that processes run side by side (one per core) try
//! different cases; the short pass is shard 0. This is random mutation, not coverage-guided
//! fuzzing (that needs a nightly toolchain).

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// The largest single allocation a case may ask for.
const ALLOCATION_LIMIT: usize = 256 << 20;
/// The longest a case may run.
const CASE_LIMIT: Duration = Duration::from_secs(10);

struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > ALLOCATION_LIMIT {
            // Refused: the process aborts with "memory allocation of N bytes failed".
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        if new_size > ALLOCATION_LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// xorshift64*: deterministic, so a failing case is reproduced from its harness and number.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const INTERESTING_U64: [u64; 7] = [0, 1, 7, 255, 1 << 31, 1 << 40, u64::MAX];
const INTERESTING_JSON: [&str; 14] = [
    "-1",
    "-3",
    "0",
    "1e308",
    "18446744073709551616",
    "4294967297",
    "1.5",
    "null",
    "\"x\"",
    "[]",
    "{}",
    "true",
    "[1,2,3]",
    "\"\\u0000\"",
];

/// One to four byte-level mutations of `input`.
fn mutate_bytes(input: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let len = out.len();
        match rng.below(7) {
            0 if len > 0 => {
                let i = rng.below(len);
                out[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                out[i] = [0u8, 0xff, 0x7f, 0x80, b'"', b'{', b'9'][rng.below(7)];
            }
            2 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                out.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = rng.below(len);
                let n = rng.below(len - i + 1).min(64);
                out.drain(i..i + n);
            }
            4 => out.truncate(rng.below(len + 1)),
            5 if len >= 8 => {
                let i = rng.below(len - 7);
                let v = INTERESTING_U64[rng.below(INTERESTING_U64.len())];
                out[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            _ if len > 0 => {
                let i = rng.below(len);
                let n = rng.below(len - i + 1).min(32);
                let copy = out[i..i + n].to_vec();
                let at = rng.below(len + 1);
                out.splice(at..at, copy);
            }
            _ => {}
        }
    }
    out
}

/// A text mutation that keeps most of the structure: swap a scalar value for another type or
/// an extreme number, drop a line, or fall back to byte mutations.
fn mutate_text(input: &[u8], rng: &mut Rng) -> Vec<u8> {
    let text = String::from_utf8_lossy(input).to_string();
    match rng.below(4) {
        0 | 1 => {
            // Values start after ':' (JSON) or '=' (TOML) and run to ',', '}', ']' or newline.
            let starts: Vec<usize> = text
                .char_indices()
                .filter(|(_, c)| *c == ':' || *c == '=')
                .map(|(i, _)| i + 1)
                .collect();
            if starts.is_empty() {
                return mutate_bytes(input, rng);
            }
            let start = starts[rng.below(starts.len())];
            let end = text[start..]
                .find([',', '}', ']', '\n'])
                .map_or(text.len(), |e| start + e);
            let value = INTERESTING_JSON[rng.below(INTERESTING_JSON.len())];
            format!("{}{value}{}", &text[..start], &text[end..]).into_bytes()
        }
        2 => {
            let lines: Vec<&str> = text.lines().collect();
            if lines.len() < 2 {
                return mutate_bytes(input, rng);
            }
            let drop = rng.below(lines.len());
            lines
                .iter()
                .enumerate()
                .filter(|(i, _)| *i != drop)
                .map(|(_, l)| *l)
                .collect::<Vec<_>>()
                .join("\n")
                .into_bytes()
        }
        _ => mutate_bytes(input, rng),
    }
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures")
}

/// A long run's time per harness (`OFLOW_FUZZ_SECONDS`, set by `cargo xtask fuzz`), else
/// `None`: the short pass runs a fixed number of cases, so it finds the same things on every
/// machine.
fn long_run() -> Option<Duration> {
    std::env::var("OFLOW_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .map(Duration::from_secs_f64)
}

/// Which random stream a harness draws its cases from (`OFLOW_FUZZ_SHARD`, default 0).
fn shard() -> u64 {
    std::env::var("OFLOW_FUZZ_SHARD")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

/// A folder for the files a harness writes per case: in memory (`/dev/shm`) where the machine
/// has it, since on ext4 rewriting a file truncates and flushes it on close, which took half
/// of a `lerobot` case.
fn scratch_dir() -> tempfile::TempDir {
    let shm = Path::new("/dev/shm");
    if shm.is_dir()
        && let Ok(dir) = tempfile::tempdir_in(shm)
    {
        return dir;
    }
    tempfile::tempdir().unwrap()
}

/// Keep the panics that oflow catches at a dependency's boundary (`VideoReader`, the parquet
/// reader's guard) out of the log; other panics still print. With `RUST_BACKTRACE=1` printing
/// each one's backtrace was a tenth of a case.
fn quiet_panics_from(dependency: &'static str) {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !info
            .location()
            .is_some_and(|l| l.file().contains(dependency))
        {
            default_hook(info);
        }
    }));
}

/// Run the regression cases of `name`, then mutated `seeds`: `short_cases` of them, or for
/// the long run's time.
fn fuzz(
    name: &str,
    short_cases: u64,
    seeds: &[Vec<u8>],
    mutate: fn(&[u8], &mut Rng) -> Vec<u8>,
    mut target: impl FnMut(&[u8]),
) {
    let mut run = |case: &str, input: &[u8]| {
        let started = Instant::now();
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(input)));
        let failures = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
        let keep = |why: &str| {
            std::fs::create_dir_all(&failures).unwrap();
            let file = failures.join(format!("{name}-{case}"));
            std::fs::write(&file, input).unwrap();
            panic!(
                "fuzz {name}, case {case}: {why}; input saved as {} (commit it under tests/fixtures/fuzz/{name}/)",
                file.display()
            );
        };
        if result.is_err() {
            keep("a panic escaped");
        }
        if started.elapsed() > CASE_LIMIT {
            keep(&format!("ran {:.1} s", started.elapsed().as_secs_f64()));
        }
    };
    let regressions = fixtures().join("fuzz").join(name);
    let mut replayed = 0;
    if let Ok(entries) = std::fs::read_dir(&regressions) {
        let mut files: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).collect();
        files.sort();
        for file in files
            .iter()
            .filter(|f| f.extension() != Some("md".as_ref()))
        {
            run(
                &file.file_name().unwrap().to_string_lossy(),
                &std::fs::read(file).unwrap(),
            );
            replayed += 1;
        }
    }
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15
        ^ name.len() as u64
        ^ shard().wrapping_mul(0xd1b5_4a32_d192_ed03));
    let started = Instant::now();
    let mut cases = 0u64;
    let budget = long_run();
    while match budget {
        Some(time) => started.elapsed() < time,
        None => cases < short_cases,
    } {
        let seed = &seeds[cases as usize % seeds.len()];
        let input = mutate(seed, &mut rng);
        run(&cases.to_string(), &input);
        cases += 1;
    }
    eprintln!(
        "fuzz {name} (shard {}): {cases} cases in {:.1} s ({replayed} regression cases), largest allocation {} KiB",
        shard(),
        started.elapsed().as_secs_f64(),
        LARGEST.load(Ordering::Relaxed) >> 10
    );
    assert!(cases > 0, "fuzz {name}: no case ran");
}

#[test]
fn safetensors_headers_and_policy_metadata() {
    let file = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs/policies/sim-plain-base.safetensors");
    let bytes = std::fs::read(&file).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    // Mutate the length field and the JSON header; keep the tensor data (it is not parsed).
    let header = bytes[..8 + n].to_vec();
    let data = bytes[8 + n..].to_vec();
    fn mutate(header: &[u8], rng: &mut Rng) -> Vec<u8> {
        if rng.below(2) == 0 {
            // A well-framed header whose JSON is mutated.
            let json = mutate_text(&header[8..], rng);
            let mut out = (json.len() as u64).to_le_bytes().to_vec();
            out.extend(json);
            out
        } else {
            mutate_bytes(header, rng)
        }
    }
    let path = Path::new("fuzz.safetensors");
    // The tensor data (5.5 MiB) sits at the end of one buffer with room before it, and each
    // case writes its header just in front: copying the data per case capped the harness at
    // about 2,200 cases/s. A header longer than the room takes the copying path.
    let room = 2 * header.len() + (64 << 10);
    let mut framed = vec![0u8; room];
    framed.extend_from_slice(&data);
    fuzz("safetensors", 20_000, &[header], mutate, |header| {
        let copied;
        let input: &[u8] = if header.len() <= room {
            let start = room - header.len();
            framed[start..room].copy_from_slice(header);
            &framed[start..]
        } else {
            copied = [header, &data[..]].concat();
            &copied
        };
        let _ = oflow_nn::store::safetensors_metadata(input);
        let _ = oflow_policy::checkpoint::header(path, input);
    });
}

#[test]
fn lerobot_metadata_and_parquet() {
    let good = fixtures().join("lerobot/v2.1");
    let dir = scratch_dir();
    let root = dir.path().join("ds");
    oflow_tests::copy_tree(&good, &root);
    let files = [
        "meta/info.json",
        "meta/episodes.jsonl",
        "meta/tasks.jsonl",
        "meta/episodes_stats.jsonl",
        "data/chunk-000/episode_000000.parquet",
    ];
    let originals: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(root.join(f)).unwrap())
        .collect();
    // An input is one byte naming the file, then that file's mutated contents. The reader
    // never reads episodes_stats.jsonl, so no seed mutates it (it keeps its byte, for the
    // committed cases).
    let seeds: Vec<Vec<u8>> = originals
        .iter()
        .enumerate()
        .filter(|(i, _)| files[*i] != "meta/episodes_stats.jsonl")
        .map(|(i, bytes)| [&[i as u8][..], bytes].concat())
        .collect();
    quiet_panics_from("parquet");
    fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
        let body = if seed[0] < 4 {
            mutate_text(&seed[1..], rng)
        } else {
            mutate_bytes(&seed[1..], rng)
        };
        [&seed[..1], &body[..]].concat()
    }
    fuzz("lerobot", 12_000, &seeds, mutate, |input| {
        let Some((&which, body)) = input.split_first() else {
            return;
        };
        let which = which as usize % files.len();
        std::fs::write(root.join(files[which]), body).unwrap();
        if let Ok(dataset) = oflow_data::LeRobotDataset::open(&root) {
            for episode in 0..dataset.num_episodes().min(3) {
                let _ = dataset.read_episode(episode);
            }
        }
        std::fs::write(root.join(files[which]), &originals[which]).unwrap();
    });
}

#[test]
fn mp4_demuxer_and_av1_decoder() {
    let lerobot = fixtures().join("lerobot");
    let seeds: Vec<Vec<u8>> = [
        "video-oflow/videos/observation.images.top/chunk-000/file-000.mp4",
        "video-v3.0/videos/observation.images.top/chunk-000/file-000.mp4",
        "video-h264-v2.1/videos/chunk-000/observation.images.top/episode_000000.mp4",
    ]
    .iter()
    .map(|f| std::fs::read(lerobot.join(f)).unwrap())
    .collect();
    let dir = scratch_dir();
    let path = dir.path().join("fuzz.mp4");
    // re_mp4 0.5.1 panics on some corrupt sample tables; VideoReader catches those at its
    // boundary.
    quiet_panics_from("re_mp4");
    fuzz("mp4", 20_000, &seeds, mutate_bytes, |input| {
        std::fs::write(&path, input).unwrap();
        if let Ok(mut reader) = oflow_data::video::VideoReader::open(&path) {
            for frame in [0, 1, 3, 2] {
                let _ = reader.frame_yuv(frame).map(|f| f.to_rgb());
            }
        }
    });
}

#[test]
fn server_requests() {
    use oflow_server::msgpack::{encode, f32_array, map, str_value};
    let request = encode(&map(vec![
        (
            "observation/state",
            f32_array(&[6], &[0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
        ),
        (
            "observation/image",
            oflow_server::msgpack::ndarray("|u1", &[2, 2, 3], vec![7; 12]),
        ),
        ("prompt", str_value("push the red block")),
    ]));
    fuzz("msgpack", 2_000_000, &[request], mutate_bytes, |input| {
        let _ = oflow_server::msgpack::decode_request(input);
    });
}

#[test]
fn toml_configs() {
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let seeds: Vec<Vec<u8>> = [
        "demo.toml",
        "demo-policy.toml",
        "tiny.toml",
        "tiny-policy.toml",
        "encoder.toml",
    ]
    .iter()
    .map(|f| std::fs::read(configs.join(f)).unwrap())
    .collect();
    fuzz("toml", 150_000, &seeds, mutate_text, |input| {
        let Ok(text) = std::str::from_utf8(input) else {
            return;
        };
        let origin = Path::new("fuzz.toml");
        use oflow_core::config::parse_toml;
        let _ = parse_toml::<oflow_trainer::stage1::ForesightTrainConfig>(text, origin);
        let _ = parse_toml::<oflow_trainer::stage2::PolicyTrainConfig>(text, origin);
        let _ = parse_toml::<oflow_trainer::stage0::EncoderTrainConfig>(text, origin);
    });
}
