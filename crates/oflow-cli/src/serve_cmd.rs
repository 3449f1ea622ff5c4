//! `oflow serve`: a policy behind the openpi websocket protocol (see `oflow-server`).

use std::io::Write;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use oflow_server::{Batching, KeyMap, PolicyBackend, ServerConfig};

#[derive(Args)]
pub struct ServeArgs {
    /// The policy to serve (RUN/policy.safetensors).
    #[arg(long)]
    policy: PathBuf,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// Port (0 picks a free one; the chosen address is printed on stdout).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Require `Authorization: Api-Key <KEY>` from clients.
    #[arg(long, env = "OFLOW_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
    /// Client key of the camera image (uint8, height x width x 3).
    #[arg(long, default_value = "observation/image")]
    image_key: String,
    /// Client key of the robot state (a float vector of the policy's state length).
    #[arg(long, default_value = "observation/state")]
    state_key: String,
    /// Client key of the instruction (str).
    #[arg(long, default_value = "prompt")]
    prompt_key: String,
    /// Batch up to this many simultaneous requests into one model call (1: off).
    #[arg(long, default_value_t = 1)]
    max_batch: usize,
    /// How long the first request of a batch waits for others, in milliseconds.
    #[arg(long, default_value_t = 2.0)]
    batch_window_ms: f64,
    /// Largest accepted message, in MiB.
    #[arg(long, default_value_t = 64)]
    max_message_mib: usize,
    /// Seed of the sampling noise (model call k uses seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    folders: crate::policy_cmd::WeightFolders,
    /// Compute device.
    #[arg(long, default_value = "flex")]
    device: String,
}

pub fn run(args: ServeArgs) -> Result<()> {
    if args.max_batch == 0 {
        bail!("--max-batch must be at least 1 (1 turns batching off)");
    }
    if !(args.batch_window_ms.is_finite() && args.batch_window_ms >= 0.0) {
        bail!("--batch-window-ms must be a non-negative number of milliseconds");
    }
    let policy = crate::policy_cmd::load_policy(&args.policy, &args.folders, &args.device)
        .with_context(|| format!("loading the policy {}", args.policy.display()))?;
    if policy.history_frames() > 1 {
        // A request carries one image; a client of the openpi protocol has no key for the
        // earlier frames, and the server cannot keep them (it is asked every few steps, not
        // at the history's stride).
        bail!(
            "{}: its foresight is conditioned on {} frames ({} control steps apart), and the websocket protocol carries one image per observation; serve a policy with foresight_history = 1, or evaluate this one with `oflow eval`",
            args.policy.display(),
            policy.history_frames(),
            policy.history_stride()
        );
    }
    let summary_line = format!(
        "{} policy: {} steps x {} actions, state {}, image {}",
        policy.spec().variant.name(),
        policy.horizon(),
        policy.action_dim(),
        policy.state_dim(),
        match policy.image_size() {
            Some([h, w]) => format!("{h}x{w}"),
            None => "any size (resized)".into(),
        }
    );
    let config = ServerConfig {
        keys: KeyMap {
            image: args.image_key,
            state: args.state_key,
            prompt: args.prompt_key,
        },
        api_key: args.api_key,
        max_message_bytes: args.max_message_mib << 20,
        batching: Batching {
            max_batch: args.max_batch,
            window: Duration::from_secs_f64(args.batch_window_ms / 1e3),
        },
        seed: args.seed,
        ..Default::default()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("oflow-serve")
        .build()
        .context("starting the async runtime")?;
    let auth = if config.api_key.is_some() {
        ", API key required"
    } else {
        ""
    };
    let summary = runtime.block_on(async {
        let address = format!("{}:{}", args.host, args.port);
        let listener = tokio::net::TcpListener::bind(&address)
            .await
            .with_context(|| {
                format!("binding {address} (is another server on that port? pick one with --port)")
            })?;
        let local = listener.local_addr().context("reading the bound address")?;
        // The address line goes to stdout so scripts that pass --port 0 can read it.
        println!("oflow serve: listening on ws://{local}");
        std::io::stdout().flush().ok();
        eprintln!("oflow serve: {summary_line}{auth}; GET /healthz; Ctrl-C or SIGTERM stops");
        oflow_server::serve(
            listener,
            PolicyBackend::new(policy),
            config,
            oflow_server::shutdown_signal(),
        )
        .await
        .context("serving")
    })?;
    eprintln!(
        "oflow serve: stopped after {} connections, {} requests, {} errors, {} unauthorized, \
         {} closes cut short (the client may have seen a reset)",
        summary.connections,
        summary.requests,
        summary.errors,
        summary.unauthorized,
        summary.cut_closes
    );
    Ok(())
}
