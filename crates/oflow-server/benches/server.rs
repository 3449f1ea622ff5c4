//! Loopback latency and throughput of `oflow serve`'s server: 1, 4 and 16 concurrent
//! websocket clients, each sending its share of a fixed number of requests one after another
//! (as openpi-client does), with batching off and on. Two backends: a real policy file (the
//! first argument; default the demo's `runs/demo/variants/oflow/policy.safetensors`), and a
//! null backend that answers instantly, which isolates the protocol's own cost (msgpack,
//! websocket, the hop to the inference thread). Prints a Markdown table for docs/BENCHMARKS.md.
//!
//!     cargo xtask bench server [POLICY]

use std::path::PathBuf;
use std::time::{Duration, Instant};

mod common;

use common::request;
use futures_util::{SinkExt, StreamExt};
use oflow_policy::{LoadOptions, Policy};
use oflow_server::msgpack;
use oflow_server::{
    Backend, Batching, InputSpec, Observation, PolicyBackend, ServerConfig, protocol,
};
use tokio_tungstenite::tungstenite::Message;

/// Answers zeros at once: what is left is the server's own overhead.
struct Null(InputSpec);

impl Backend for Null {
    fn spec(&self) -> InputSpec {
        self.0.clone()
    }
    fn infer(&mut self, batch: &[Observation], _seed: u64) -> Result<Vec<Vec<f32>>, String> {
        Ok(vec![
            vec![0.0; self.0.action_horizon * self.0.action_dim];
            batch.len()
        ])
    }
}

struct Row {
    clients: usize,
    batching: bool,
    p50: f64,
    p99: f64,
    rps: f64,
    mean_batch: f64,
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i]
}

async fn client(port: u16, body: Vec<u8>, n: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{port}"))
        .await
        .expect("connect");
    let _metadata = ws.next().await.expect("metadata").expect("metadata");
    let mut latencies = Vec::with_capacity(n);
    let mut batches = Vec::with_capacity(n);
    for _ in 0..n {
        let start = Instant::now();
        ws.send(Message::Binary(body.clone().into()))
            .await
            .expect("send");
        let reply = loop {
            match ws.next().await.expect("reply").expect("reply") {
                Message::Binary(b) => break b,
                Message::Text(t) => panic!("server error: {t}"),
                _ => continue,
            }
        };
        latencies.push(start.elapsed().as_secs_f64() * 1e3);
        let items = msgpack::decode_request(&reply).expect("reply decodes");
        if let Some(msgpack::Item::Number(b)) = items.get("server_timing/batch") {
            batches.push(*b);
        }
    }
    let _ = ws.close(None).await;
    (latencies, batches)
}

fn measure<B: Backend + Send + 'static>(make: impl Fn() -> B, total_requests: usize) -> Vec<Row> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let mut rows = Vec::new();
    for batching in [false, true] {
        for clients in [1usize, 4, 16] {
            let backend = make();
            let spec = backend.spec();
            let body = request(&spec);
            let config = ServerConfig {
                batching: Batching {
                    max_batch: if batching { 16 } else { 1 },
                    window: Duration::from_millis(2),
                },
                ..Default::default()
            };
            let per_client = total_requests.div_ceil(clients);
            let row = runtime.block_on(async {
                let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
                let port = listener.local_addr().unwrap().port();
                let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
                let server = tokio::spawn(oflow_server::serve(listener, backend, config, async {
                    let _ = stop_rx.await;
                }));
                // Warm-up: one request (first-call allocation, lazy init).
                client(port, body.clone(), 1).await;
                let start = Instant::now();
                let tasks: Vec<_> = (0..clients)
                    .map(|_| tokio::spawn(client(port, body.clone(), per_client)))
                    .collect();
                let mut all = Vec::new();
                let mut batches = Vec::new();
                for t in tasks {
                    let (l, b) = t.await.unwrap();
                    all.extend(l);
                    batches.extend(b);
                }
                let wall = start.elapsed().as_secs_f64();
                let _ = stop_tx.send(());
                server.await.unwrap().unwrap();
                all.sort_by(f64::total_cmp);
                Row {
                    clients,
                    batching,
                    p50: percentile(&all, 0.5),
                    p99: percentile(&all, 0.99),
                    rps: all.len() as f64 / wall,
                    mean_batch: batches.iter().sum::<f64>() / batches.len().max(1) as f64,
                }
            });
            eprintln!(
                "  {} clients, batching {}: p50 {:.2} ms, p99 {:.2} ms, {:.1} req/s",
                row.clients,
                if row.batching { "on" } else { "off" },
                row.p50,
                row.p99,
                row.rps
            );
            rows.push(row);
        }
    }
    rows
}

fn table(title: &str, rows: &[Row]) {
    println!("\n**{title}**\n");
    println!("| clients | batching | p50 ms | p99 ms | requests/s | mean batch |");
    println!("|---|---|---|---|---|---|");
    for r in rows {
        println!(
            "| {} | {} | {:.2} | {:.2} | {:.1} | {:.2} |",
            r.clients,
            if r.batching {
                "max 16, 2 ms window"
            } else {
                "off"
            },
            r.p50,
            r.p99,
            r.rps,
            r.mean_batch
        );
    }
}

fn main() {
    let path = std::env::args()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../runs/demo/variants/oflow/policy.safetensors"
            ))
        });
    let device = burn::tensor::Device::flex();
    let policy = Policy::load(&path, &LoadOptions::default(), &device).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (pass a policy file: cargo xtask bench server PATH; `cargo xtask demo` or `cargo xtask smoke` make one)",
            path.display()
        )
    });
    let spec = PolicyBackend::new(policy).spec();
    let body = request(&spec);
    println!(
        "request: {} bytes ({}x{} image, state {}), reply {} x {} float32",
        body.len(),
        spec.image_size.unwrap_or(spec.preferred_image_size)[0],
        spec.image_size.unwrap_or(spec.preferred_image_size)[1],
        spec.state_dim,
        spec.action_horizon,
        spec.action_dim
    );
    // The request must pass the server's own checks.
    let items = msgpack::decode_request(&body).unwrap();
    protocol::observation(&items, &spec, &Default::default()).expect("valid request");

    eprintln!("null backend (protocol overhead):");
    let null_spec = spec.clone();
    let rows = measure(|| Null(null_spec.clone()), 480);
    table(
        "Null backend: the server's own overhead (480 requests per row)",
        &rows,
    );

    eprintln!("policy {}:", path.display());
    let rows = measure(
        || {
            PolicyBackend::new(
                Policy::load(&path, &LoadOptions::default(), &device).expect("loads again"),
            )
        },
        96,
    );
    table(
        &format!("Policy {} (96 requests per row)", path.display()),
        &rows,
    );
}
