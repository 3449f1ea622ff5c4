//! Soak test of `oflow serve` as a process: 16 websocket clients on loopback for N minutes,
//! valid requests mixed with malformed ones (random bytes, truncated msgpack, a wrong state
//! length, text frames), oversized messages, and clients that vanish after a request or in the
//! middle of a frame. It checks what a long-running deployment needs: every valid request
//! answered, the server's resident memory flat after the first minute (within 5 %), no file
//! descriptor or thread left behind once the clients are gone, and a clean exit on SIGTERM.
//! Prints a Markdown table for docs/BENCHMARKS.md and exits non-zero when a target is missed.
//! Linux only (it reads `/proc`).
//!
//!     cargo xtask bench soak POLICY [--minutes N] [--clients N]
//!
//! What it does not measure: latency under load (`cargo xtask bench server` does), or a
//! backend that fails (the policy here answers every valid request).

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{request, request_with_state};
use futures_util::{SinkExt, StreamExt};
use oflow_policy::{LoadOptions, Policy};
use oflow_server::msgpack::{self, Item};
use oflow_server::{Backend, InputSpec, PolicyBackend};
use tokio::io::AsyncWriteExt;
use tokio_tungstenite::MaybeTlsStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

/// The server's message limit in the soak (`--max-message-mib`); oversized messages exceed it.
const MAX_MESSAGE_MIB: usize = 1;
/// How long a client waits for any one answer before counting it lost.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(60);
/// How long descriptors and threads may take to return to the idle count after the clients go
/// (tokio's blocking threads idle out after 10 s).
const SETTLE: Duration = Duration::from_secs(20);

struct Options {
    oflow: PathBuf,
    policy: PathBuf,
    minutes: f64,
    clients: usize,
}

fn options() -> Result<Options, String> {
    let mut oflow = None;
    let mut policy = None;
    let (mut minutes, mut clients) = (10.0, 16);
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        let mut value = |flag: &str| it.next().ok_or(format!("{flag} needs a value"));
        match a.as_str() {
            "--oflow" => oflow = Some(PathBuf::from(value("--oflow")?)),
            "--minutes" => {
                let v = value("--minutes")?;
                minutes = v
                    .parse::<f64>()
                    .ok()
                    .filter(|m| m.is_finite() && *m > 0.0)
                    .ok_or(format!("--minutes {v}: expected a positive number"))?;
            }
            "--clients" => {
                let v = value("--clients")?;
                clients = v
                    .parse::<usize>()
                    .ok()
                    .filter(|c| *c > 0)
                    .ok_or(format!("--clients {v}: expected a positive whole number"))?;
            }
            // cargo bench passes --bench to harness-less targets.
            "--bench" => {}
            flag if flag.starts_with("--") => return Err(format!("unknown option {flag}")),
            path => policy = Some(PathBuf::from(path)),
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    Ok(Options {
        oflow: oflow.unwrap_or_else(|| root.join("target/release/oflow")),
        policy: policy.ok_or(
            "pass a policy file: cargo xtask bench soak POLICY (`cargo xtask smoke` makes runs/smoke-pipeline/policy/policy.safetensors)",
        )?,
        minutes,
        clients,
    })
}

/// What the clients saw, summed over all of them.
#[derive(Default)]
struct Counts {
    valid_sent: AtomicU64,
    valid_answered: AtomicU64,
    malformed_sent: AtomicU64,
    malformed_refused: AtomicU64,
    oversized_sent: AtomicU64,
    oversized_closed_1009: AtomicU64,
    vanished_after_request: AtomicU64,
    vanished_mid_frame: AtomicU64,
    connections: AtomicU64,
}

fn add(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

fn get(c: &AtomicU64) -> u64 {
    c.load(Ordering::Relaxed)
}

/// splitmix64: a client's reproducible choice of what to send next.
struct Draw(u64);

impl Draw {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

type Ws = tokio_tungstenite::WebSocketStream<MaybeTlsStream<tokio::net::TcpStream>>;

/// The next data or close message within [`ANSWER_TIMEOUT`]; `None` when the connection ended
/// or nothing came.
async fn next_message(ws: &mut Ws) -> Option<Message> {
    loop {
        match tokio::time::timeout(ANSWER_TIMEOUT, ws.next()).await {
            Ok(Some(Ok(Message::Ping(_) | Message::Pong(_)))) => continue,
            Ok(Some(Ok(m))) => return Some(m),
            _ => return None,
        }
    }
}

/// A masked client frame header for a binary message of `len` bytes, its length in the
/// shortest form (RFC 6455 §5.2).
fn binary_frame_header(len: usize, mask: [u8; 4]) -> Vec<u8> {
    let mut head = vec![0x82];
    match len {
        0..126 => head.push(0x80 | len as u8),
        126..65536 => {
            head.push(0x80 | 126);
            head.extend_from_slice(&(len as u16).to_be_bytes());
        }
        _ => {
            head.push(0x80 | 127);
            head.extend_from_slice(&(len as u64).to_be_bytes());
        }
    }
    head.extend_from_slice(&mask);
    head
}

/// One client, one valid request, a clean close: the server's first-call allocations happen
/// before the idle counts are read.
async fn warm_up(url: &str, bodies: &Bodies) -> Result<(), String> {
    let (mut ws, _) = tokio_tungstenite::connect_async(url)
        .await
        .map_err(|e| format!("connecting to {url}: {e}"))?;
    let _metadata = next_message(&mut ws).await;
    ws.send(Message::Binary(bodies.valid.clone().into()))
        .await
        .map_err(|e| e.to_string())?;
    match next_message(&mut ws).await {
        Some(Message::Binary(_)) => {}
        other => return Err(format!("the warm-up request got {other:?}, not actions")),
    }
    let _ = ws.close(None).await;
    while let Ok(Some(Ok(_))) = tokio::time::timeout(Duration::from_secs(5), ws.next()).await {}
    Ok(())
}

struct Bodies {
    valid: Vec<u8>,
    wrong_state: Vec<u8>,
    oversized: Vec<u8>,
    horizon_x_dim: usize,
}

/// What went wrong for the clients (lost requests, failed connects), for the report.
type Problems = Arc<Mutex<Vec<String>>>;

async fn client(
    url: String,
    index: u64,
    deadline: Instant,
    bodies: Arc<Bodies>,
    counts: Arc<Counts>,
    problems: Problems,
) {
    let mut draw = Draw(0x50a4 ^ index.wrapping_mul(0x1000_0000_01b3));
    let report = |why: String| problems.lock().unwrap().push(why);
    'connect: while Instant::now() < deadline {
        let mut ws = match tokio_tungstenite::connect_async(&url).await {
            Ok((ws, _)) => ws,
            Err(e) => {
                report(format!("client {index}: connect failed: {e}"));
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        add(&counts.connections);
        if !matches!(next_message(&mut ws).await, Some(Message::Binary(_))) {
            report(format!("client {index}: no metadata message on connect"));
            continue;
        }
        while Instant::now() < deadline {
            let roll = draw.below(100);
            match roll {
                // A valid request: it must be answered with actions of the policy's shape.
                0..80 => {
                    add(&counts.valid_sent);
                    if ws
                        .send(Message::Binary(bodies.valid.clone().into()))
                        .await
                        .is_err()
                    {
                        report(format!("client {index}: sending a valid request failed"));
                        continue 'connect;
                    }
                    match next_message(&mut ws).await {
                        Some(Message::Binary(reply)) => match msgpack::decode_request(&reply)
                            .ok()
                            .and_then(|items| match items.get("actions") {
                                Some(Item::Array(a)) => Some(a.to_f32().len()),
                                _ => None,
                            }) {
                            Some(n) if n == bodies.horizon_x_dim => add(&counts.valid_answered),
                            other => report(format!(
                                "client {index}: a reply without {} actions ({other:?})",
                                bodies.horizon_x_dim
                            )),
                        },
                        Some(other) => {
                            report(format!("client {index}: a valid request got {other:?}"));
                            continue 'connect;
                        }
                        None => {
                            report(format!("client {index}: a valid request got no answer"));
                            continue 'connect;
                        }
                    }
                }
                // Malformed: refused with a text frame, and the connection keeps serving.
                80..90 => {
                    add(&counts.malformed_sent);
                    let message = match draw.below(4) {
                        0 => {
                            let n = 1 + draw.below(4096) as usize;
                            Message::Binary(
                                (0..n).map(|_| draw.next() as u8).collect::<Vec<_>>().into(),
                            )
                        }
                        1 => {
                            let cut = draw.below(bodies.valid.len() as u64) as usize;
                            Message::Binary(bodies.valid[..cut].to_vec().into())
                        }
                        2 => Message::Binary(bodies.wrong_state.clone().into()),
                        _ => Message::Text("{\"observation/state\": [0.0]}".into()),
                    };
                    if ws.send(message).await.is_err() {
                        continue 'connect;
                    }
                    match next_message(&mut ws).await {
                        Some(Message::Text(_)) => add(&counts.malformed_refused),
                        _ => continue 'connect,
                    }
                }
                // Oversized: the server closes with 1009 (message too big).
                90..93 => {
                    add(&counts.oversized_sent);
                    let _ = ws
                        .send(Message::Binary(bodies.oversized.clone().into()))
                        .await;
                    if let Some(Message::Close(Some(frame))) = next_message(&mut ws).await
                        && frame.code == CloseCode::Size
                    {
                        add(&counts.oversized_closed_1009);
                    }
                    continue 'connect;
                }
                // Vanish after a request, before its answer.
                93..97 => {
                    add(&counts.vanished_after_request);
                    let _ = ws.send(Message::Binary(bodies.valid.clone().into())).await;
                    drop(ws);
                    continue 'connect;
                }
                // Vanish in the middle of a frame: half a request's bytes, then EOF.
                _ => {
                    add(&counts.vanished_mid_frame);
                    if let MaybeTlsStream::Plain(tcp) = ws.get_mut() {
                        let mut bytes = binary_frame_header(bodies.valid.len(), [0; 4]);
                        bytes.extend_from_slice(&bodies.valid[..bodies.valid.len() / 2]);
                        let _ = tcp.write_all(&bytes).await;
                        let _ = tcp.flush().await;
                    }
                    drop(ws);
                    continue 'connect;
                }
            }
        }
        let _ = ws.close(None).await;
        // Read to the end, so the server's side closes cleanly.
        while let Ok(Some(Ok(_))) = tokio::time::timeout(Duration::from_secs(5), ws.next()).await {}
    }
}

/// Resident set, open descriptors and threads of process `pid`.
#[derive(Debug, Clone, Copy)]
struct Sample {
    at: f64,
    rss_kib: u64,
    fds: usize,
    threads: usize,
}

fn sample(pid: u32, at: f64) -> Option<Sample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss_kib = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    let count = |dir: &str| std::fs::read_dir(format!("/proc/{pid}/{dir}")).map(|d| d.count());
    Some(Sample {
        at,
        rss_kib,
        fds: count("fd").ok()?,
        threads: count("task").ok()?,
    })
}

/// The server process; killed when dropped before it exited, so a soak that fails early
/// leaves no server behind.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// The lines the server wrote to stderr so far.
type StderrLines = Arc<Mutex<Vec<String>>>;

/// `oflow serve` on a free port, and the port.
fn start_server(o: &Options) -> Result<(Server, u16, StderrLines), String> {
    let mut child = Command::new(&o.oflow)
        .args(["serve", "--port", "0", "--max-message-mib"])
        .arg(MAX_MESSAGE_MIB.to_string())
        .arg("--policy")
        .arg(&o.policy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            format!(
                "starting {}: {e} (build it: cargo build --release -p oflow-cli, or pass --oflow PATH)",
                o.oflow.display()
            )
        })?;
    let stderr_lines: StderrLines = Arc::default();
    let sink = stderr_lines.clone();
    let stderr = child.stderr.take().expect("piped");
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
    let mut line = String::new();
    let read = stdout.read_line(&mut line).map_err(|e| e.to_string())?;
    let port = line
        .trim()
        .rsplit(':')
        .next()
        .and_then(|p| p.parse::<u16>().ok())
        .filter(|_| read > 0);
    let server = Server(child);
    match port {
        Some(port) => Ok((server, port, stderr_lines)),
        None => {
            drop(server);
            Err(format!(
                "oflow serve did not print its address (stdout {line:?}); its stderr: {}",
                stderr_lines.lock().unwrap().join(" | ")
            ))
        }
    }
}

fn main() {
    if let Err(e) = run() {
        eprintln!("soak: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), String> {
    let o = options()?;
    let policy = Policy::load(
        &o.policy,
        &LoadOptions::default(),
        &burn::tensor::Device::flex(),
    )
    .map_err(|e| format!("{}: {e}", o.policy.display()))?;
    let spec: InputSpec = PolicyBackend::new(policy).spec();
    let valid = request(&spec);
    let bodies = Arc::new(Bodies {
        wrong_state: request_with_state(&spec, spec.state_dim + 3),
        oversized: vec![0x80; (MAX_MESSAGE_MIB << 20) + 1024],
        horizon_x_dim: spec.action_horizon * spec.action_dim,
        valid,
    });
    let (mut server, port, server_stderr) = start_server(&o)?;
    let pid = server.0.id();
    let url = format!("ws://127.0.0.1:{port}");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| e.to_string())?;
    let counts = Arc::new(Counts::default());
    let problems: Problems = Arc::default();
    // Warm-up: one client, one request (first-call allocations), then the idle counts.
    runtime.block_on(warm_up(&url, &bodies))?;
    std::thread::sleep(Duration::from_secs(2));
    let idle = sample(pid, 0.0).ok_or("reading the server's /proc entry")?;
    eprintln!(
        "soak: {} clients for {} min against {} (pid {pid}, port {port}); idle: {} KiB, {} fds, {} threads",
        o.clients,
        o.minutes,
        o.policy.display(),
        idle.rss_kib,
        idle.fds,
        idle.threads
    );

    let duration = Duration::from_secs_f64(o.minutes * 60.0);
    let started = Instant::now();
    let deadline = started + duration;
    let samples = Arc::new(Mutex::new(Vec::<Sample>::new()));
    let stop = Arc::new(AtomicBool::new(false));
    let monitor = {
        let (samples, stop, counts) = (samples.clone(), stop.clone(), counts.clone());
        std::thread::spawn(move || {
            let mut next_report = 60.0;
            while !stop.load(Ordering::Relaxed) {
                let at = started.elapsed().as_secs_f64();
                if let Some(s) = sample(pid, at) {
                    if at >= next_report {
                        eprintln!(
                            "soak: {:.0} min, {} valid requests answered, RSS {} KiB, {} fds, {} threads",
                            at / 60.0,
                            get(&counts.valid_answered),
                            s.rss_kib,
                            s.fds,
                            s.threads
                        );
                        next_report += 60.0;
                    }
                    samples.lock().unwrap().push(s);
                }
                std::thread::sleep(Duration::from_millis(500));
            }
        })
    };
    runtime.block_on(async {
        let tasks: Vec<_> = (0..o.clients as u64)
            .map(|i| {
                tokio::spawn(client(
                    url.clone(),
                    i,
                    deadline,
                    bodies.clone(),
                    counts.clone(),
                    problems.clone(),
                ))
            })
            .collect();
        for t in tasks {
            let _ = t.await;
        }
    });
    stop.store(true, Ordering::Relaxed);
    let _ = monitor.join();
    let wall = started.elapsed().as_secs_f64();
    let samples = samples.lock().unwrap().clone();
    // Under load: RSS at the end of the first minute (of the first half, for a run under two
    // minutes) against the last sample of the run.
    let reference_at = (60.0f64).min(duration.as_secs_f64() / 2.0);
    let reference = samples
        .iter()
        .find(|s| s.at >= reference_at)
        .copied()
        .ok_or("no memory sample after the first minute: the run was too short")?;
    let last = *samples.last().expect("a sample");
    let peak = samples.iter().map(|s| s.rss_kib).max().unwrap_or(0);
    let growth = (last.rss_kib as f64 / reference.rss_kib as f64 - 1.0) * 100.0;

    // The clients are gone: descriptors and threads must return to their idle counts.
    let settle_start = Instant::now();
    let settled = loop {
        let s = sample(pid, 0.0).ok_or("the server exited before SIGTERM")?;
        if (s.fds <= idle.fds && s.threads <= idle.threads) || settle_start.elapsed() > SETTLE {
            break s;
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    let settle_s = settle_start.elapsed().as_secs_f64();

    let term_start = Instant::now();
    let kill = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()
        .map_err(|e| format!("sending SIGTERM: {e}"))?;
    if !kill.success() {
        return Err(format!("kill -TERM {pid} failed"));
    }
    let exit = loop {
        if let Some(status) = server.0.try_wait().map_err(|e| e.to_string())? {
            break Some(status);
        }
        if term_start.elapsed() > Duration::from_secs(30) {
            // Dropping the guard kills it.
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let term_s = term_start.elapsed().as_secs_f64();
    // The stderr thread sees EOF once the process is gone.
    std::thread::sleep(Duration::from_millis(200));
    let summary = server_stderr
        .lock()
        .unwrap()
        .iter()
        .rev()
        .find(|l| l.contains("stopped after"))
        .cloned()
        .unwrap_or_else(|| "(no summary line)".into());

    let c = &counts;
    let lost = get(&c.valid_sent) - get(&c.valid_answered);
    let checks = [
        (
            "every valid request answered",
            lost == 0,
            format!("{lost} lost"),
        ),
        (
            "malformed requests refused with a text frame",
            get(&c.malformed_refused) == get(&c.malformed_sent),
            format!("{} / {}", get(&c.malformed_refused), get(&c.malformed_sent)),
        ),
        (
            "oversized messages closed with 1009",
            get(&c.oversized_closed_1009) == get(&c.oversized_sent),
            format!(
                "{} / {}",
                get(&c.oversized_closed_1009),
                get(&c.oversized_sent)
            ),
        ),
        (
            "RSS at the end within 5 % of the first minute's",
            growth.abs() <= 5.0,
            format!("{growth:+.2} %"),
        ),
        (
            "no descriptor or thread left after the clients",
            settled.fds <= idle.fds && settled.threads <= idle.threads,
            format!(
                "fds {} → {}, threads {} → {} ({settle_s:.1} s)",
                idle.fds, settled.fds, idle.threads, settled.threads
            ),
        ),
        (
            "clean exit on SIGTERM",
            exit.is_some_and(|s| s.success()),
            match exit {
                Some(s) => format!("{s} after {term_s:.2} s"),
                None => "still running after 30 s (killed)".into(),
            },
        ),
    ];

    println!(
        "\n**Soak: {} clients, {:.1} min, {}** (server: `oflow serve --max-message-mib {MAX_MESSAGE_MIB}`)\n",
        o.clients,
        wall / 60.0,
        o.policy.display()
    );
    println!("| what | count |");
    println!("|---|---|");
    for (what, n) in [
        ("connections", get(&c.connections)),
        ("valid requests sent", get(&c.valid_sent)),
        ("valid requests answered", get(&c.valid_answered)),
        ("malformed requests", get(&c.malformed_sent)),
        ("oversized messages", get(&c.oversized_sent)),
        ("vanished after a request", get(&c.vanished_after_request)),
        ("vanished mid-frame", get(&c.vanished_mid_frame)),
    ] {
        println!("| {what} | {n} |");
    }
    println!(
        "\n| memory and handles | idle | after {reference_at:.0} s | end | peak |\n|---|---|---|---|---|"
    );
    println!(
        "| RSS (KiB) | {} | {} | {} | {peak} |",
        idle.rss_kib, reference.rss_kib, last.rss_kib
    );
    println!(
        "| descriptors | {} | {} | {} (settled {}) | |",
        idle.fds, reference.fds, last.fds, settled.fds
    );
    println!(
        "| threads | {} | {} | {} (settled {}) | |",
        idle.threads, reference.threads, last.threads, settled.threads
    );
    println!("\n| check | result | |\n|---|---|---|");
    for (what, ok, detail) in &checks {
        println!(
            "| {what} | {} | {detail} |",
            if *ok { "pass" } else { "FAIL" }
        );
    }
    println!("\nserver: {summary}");
    let problems = problems.lock().unwrap();
    for l in problems.iter().take(10) {
        eprintln!("soak: {l}");
    }
    let failed: Vec<&str> = checks
        .iter()
        .filter(|(_, ok, _)| !ok)
        .map(|(w, _, _)| *w)
        .collect();
    if failed.is_empty() {
        Ok(())
    } else {
        Err(format!("missed: {}", failed.join("; ")))
    }
}
