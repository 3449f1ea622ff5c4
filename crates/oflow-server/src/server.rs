//! The websocket server: accept loop, `GET /healthz`, the API-key check, one task per
//! connection, and graceful shutdown. Each connection gets the metadata as its first binary
//! message, then answers each binary observation with a binary reply or a text error and goes
//! on serving. Inference itself runs on the [`crate::worker`] thread.

use std::collections::VecDeque;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinSet;
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::protocol::frame::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message, http};

use crate::ServerError;
use crate::msgpack::{self, f32_array, map};
use crate::protocol::{self, InputSpec, KeyMap};
use crate::worker::{self, Backend, Batching, Job, Reply};

/// Server settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerConfig {
    /// Client keys of the policy inputs.
    pub keys: KeyMap,
    /// When set, clients must send `Authorization: Api-Key <key>`.
    pub api_key: Option<String>,
    /// Largest accepted message in bytes (default 64 MiB); a larger one closes the connection
    /// with code 1009.
    pub max_message_bytes: usize,
    /// Batching of simultaneous requests (default off).
    pub batching: Batching,
    /// Seed of the sampling noise; model call `k` uses `seed + k`.
    pub seed: u64,
    /// How long shutdown waits for requests in flight before closing connections.
    pub shutdown_grace: Duration,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            keys: KeyMap::default(),
            api_key: None,
            max_message_bytes: 64 << 20,
            batching: Batching::default(),
            seed: 0,
            shutdown_grace: Duration::from_secs(10),
        }
    }
}

/// Counts over the server's life.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServeSummary {
    /// Websocket connections accepted.
    pub connections: u64,
    /// Observations answered with actions.
    pub requests: u64,
    /// Requests answered with a text error.
    pub errors: u64,
    /// Connections refused for a missing or wrong API key.
    pub unauthorized: u64,
}

#[derive(Default)]
struct Counters {
    connections: AtomicU64,
    requests: AtomicU64,
    errors: AtomicU64,
    unauthorized: AtomicU64,
}

struct Shared {
    spec: InputSpec,
    keys: KeyMap,
    api_key: Option<String>,
    metadata: Vec<u8>,
    ws_config: WebSocketConfig,
    jobs: mpsc::Sender<Job>,
    counters: Counters,
}

/// Serve `backend` on `listener` until `shutdown` resolves, then stop accepting, let requests
/// in flight finish (up to [`ServerConfig::shutdown_grace`]), close every connection with
/// code 1001 and return the counts.
///
/// # Errors
/// Accepting failed for a reason other than a single bad connection, or the inference thread
/// panicked.
pub async fn serve<B, F>(
    listener: TcpListener,
    backend: B,
    config: ServerConfig,
    shutdown: F,
) -> Result<ServeSummary, ServerError>
where
    B: Backend + Send + 'static,
    F: Future<Output = ()>,
{
    let spec = backend.spec();
    let metadata = msgpack::encode(&protocol::metadata(
        &spec,
        &config.keys,
        config.batching.max_batch,
    ));
    let (jobs, queue) = mpsc::channel();
    let batching = config.batching;
    let seed = config.seed;
    let worker = std::thread::Builder::new()
        .name("oflow-inference".into())
        .spawn(move || worker::run(backend, queue, batching, seed))
        .map_err(|source| ServerError::Io {
            what: "starting the inference thread".into(),
            source,
        })?;
    let shared = Arc::new(Shared {
        spec,
        keys: config.keys.clone(),
        api_key: config.api_key.clone(),
        metadata,
        ws_config: WebSocketConfig::default()
            .max_message_size(Some(config.max_message_bytes))
            .max_frame_size(Some(config.max_message_bytes)),
        jobs,
        counters: Counters::default(),
    });
    let (stop_tx, stop_rx) = watch::channel(false);
    let mut tasks = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok((stream, _peer)) => {
                    let _ = stream.set_nodelay(true);
                    tasks.spawn(connection(stream, shared.clone(), stop_rx.clone()));
                }
                // One client's failed handshake (reset, fd pressure) must not stop the server.
                Err(e) if is_transient(&e) => tokio::time::sleep(Duration::from_millis(10)).await,
                Err(source) => {
                    return Err(ServerError::Io { what: "accepting a connection".into(), source })
                }
            },
            Some(_) = tasks.join_next(), if !tasks.is_empty() => {}
            _ = &mut shutdown => break,
        }
    }
    drop(listener);
    let _ = stop_tx.send(true);
    let drained = tokio::time::timeout(config.shutdown_grace, async {
        while tasks.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tasks.abort_all();
        while tasks.join_next().await.is_some() {}
    }
    let summary = ServeSummary {
        connections: shared.counters.connections.load(Ordering::Relaxed),
        requests: shared.counters.requests.load(Ordering::Relaxed),
        errors: shared.counters.errors.load(Ordering::Relaxed),
        unauthorized: shared.counters.unauthorized.load(Ordering::Relaxed),
    };
    // Dropping the last sender ends the inference loop.
    drop(shared);
    tokio::task::spawn_blocking(move || worker.join())
        .await
        .map_err(|e| ServerError::Worker(e.to_string()))?
        .map_err(|_| ServerError::Worker("see the panic message above".into()))?;
    Ok(summary)
}

fn is_transient(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::Interrupted
            | io::ErrorKind::WouldBlock
    ) || e.raw_os_error() == Some(24) // EMFILE: too many open files, retry shortly
}

/// Resolves on SIGINT or SIGTERM (SIGINT only off Unix).
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match (
            signal(SignalKind::interrupt()),
            signal(SignalKind::terminate()),
        ) {
            (Ok(mut int), Ok(mut term)) => {
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                }
            }
            _ => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// A stream that first replays bytes already read (the HTTP head), then reads the socket.
struct Prefixed {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl AsyncRead for Prefixed {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        if self.pos < self.head.len() {
            let n = buf.remaining().min(self.head.len() - self.pos);
            let start = self.pos;
            buf.put_slice(&self.head[start..start + n]);
            self.pos += n;
            return Poll::Ready(Ok(()));
        }
        Pin::new(&mut self.inner).poll_read(cx, buf)
    }
}

impl AsyncWrite for Prefixed {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

const MAX_HEAD: usize = 16 << 10;

/// Read up to the end of the HTTP request head.
async fn read_head(stream: &mut TcpStream) -> io::Result<Vec<u8>> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    loop {
        let n = stream.read(&mut buf).await?;
        if n == 0 {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
        head.extend_from_slice(&buf[..n]);
        if head.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(head);
        }
        if head.len() > MAX_HEAD {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "HTTP head too long",
            ));
        }
    }
}

fn is_upgrade(head: &[u8]) -> bool {
    let text = String::from_utf8_lossy(head).to_ascii_lowercase();
    text.lines()
        .any(|l| l.starts_with("upgrade:") && l.contains("websocket"))
}

fn request_path(head: &[u8]) -> String {
    let text = String::from_utf8_lossy(head);
    let line = text.lines().next().unwrap_or_default();
    let mut parts = line.split_whitespace();
    let method = parts.next().unwrap_or_default();
    let path = parts.next().unwrap_or_default();
    format!("{method} {path}")
}

async fn plain_http(stream: &mut TcpStream, head: &[u8]) {
    let (status, body) = match request_path(head).as_str() {
        "GET /healthz" | "HEAD /healthz" => ("200 OK", "OK\n".to_string()),
        _ => (
            "426 Upgrade Required",
            "oflow serve speaks websocket (openpi protocol); GET /healthz for a health check\n"
                .to_string(),
        ),
    };
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(response.as_bytes()).await;
    let _ = stream.shutdown().await;
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn close(code: CloseCode, reason: &str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }))
}

async fn connection(mut stream: TcpStream, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let head = match tokio::time::timeout(Duration::from_secs(30), read_head(&mut stream)).await {
        Ok(Ok(head)) => head,
        _ => return,
    };
    if !is_upgrade(&head) {
        plain_http(&mut stream, &head).await;
        return;
    }
    let expected_key = shared.api_key.clone();
    let authorized = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let flag = authorized.clone();
    let check = move |request: &Request, response: Response| -> Result<Response, ErrorResponse> {
        let Some(key) = &expected_key else {
            return Ok(response);
        };
        let sent = request
            .headers()
            .get(http::header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Api-Key "));
        if sent.is_some_and(|s| constant_time_eq(s.as_bytes(), key.as_bytes())) {
            return Ok(response);
        }
        flag.store(false, Ordering::Relaxed);
        let message = if sent.is_some() {
            "wrong API key"
        } else {
            "this server needs an API key: send the header 'Authorization: Api-Key <key>'"
        };
        Err(http::Response::builder()
            .status(http::StatusCode::UNAUTHORIZED)
            .body(Some(message.to_string()))
            .expect("a valid response"))
    };
    let stream = Prefixed {
        head,
        pos: 0,
        inner: stream,
    };
    let ws = tokio_tungstenite::accept_hdr_async_with_config(stream, check, Some(shared.ws_config))
        .await;
    let mut ws = match ws {
        Ok(ws) => ws,
        Err(_) => {
            if !authorized.load(Ordering::Relaxed) {
                shared.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
            }
            return;
        }
    };
    shared.counters.connections.fetch_add(1, Ordering::Relaxed);
    if ws
        .send(Message::Binary(shared.metadata.clone().into()))
        .await
        .is_err()
    {
        return;
    }
    let mut pending: VecDeque<Message> = VecDeque::new();
    loop {
        let message = match pending.pop_front() {
            Some(m) => m,
            None => tokio::select! {
                m = ws.next() => match m {
                    Some(Ok(m)) => m,
                    Some(Err(WsError::Capacity(e))) => {
                        let _ = ws.send(close(CloseCode::Size, &format!("message too large: {e}"))).await;
                        return;
                    }
                    _ => return,
                },
                _ = stop.changed() => {
                    let _ = ws.send(close(CloseCode::Away, "server shutting down")).await;
                    return;
                }
            },
        };
        let reply = match message {
            Message::Binary(bytes) => {
                match answer(&bytes, &shared, &mut ws, &mut pending).await {
                    Some(reply) => reply,
                    None => return, // the client went away while we were computing
                }
            }
            Message::Text(_) => Message::Text(
                "oflow serve: expected a binary msgpack observation, got a text frame".into(),
            ),
            Message::Close(_) => return,
            _ => continue, // pings are answered by the websocket layer
        };
        if matches!(reply, Message::Text(_)) {
            shared.counters.errors.fetch_add(1, Ordering::Relaxed);
        } else {
            shared.counters.requests.fetch_add(1, Ordering::Relaxed);
        }
        if ws.send(reply).await.is_err() {
            return;
        }
    }
}

/// Check, queue and await one observation. Returns `None` when the client closed meanwhile.
async fn answer(
    bytes: &[u8],
    shared: &Shared,
    ws: &mut WebSocketStream<Prefixed>,
    pending: &mut VecDeque<Message>,
) -> Option<Message> {
    let observation = match msgpack::decode_request(bytes)
        .and_then(|items| protocol::observation(&items, &shared.spec, &shared.keys))
    {
        Ok(o) => o,
        Err(e) => return Some(Message::Text(e.to_string().into())),
    };
    let (reply_tx, mut reply_rx) = oneshot::channel::<Reply>();
    let job = Job {
        observation,
        arrived: Instant::now(),
        reply: reply_tx,
    };
    if shared.jobs.send(job).is_err() {
        return Some(Message::Text(
            "oflow serve: the inference thread has stopped".into(),
        ));
    }
    // Keep reading while the model works, so pings are answered and a close is noticed.
    let reply = loop {
        tokio::select! {
            r = &mut reply_rx => break r,
            m = ws.next() => match m {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return None,
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(other)) => pending.push_back(other),
            },
        }
    };
    Some(match reply {
        Ok(Ok((actions, timing))) => {
            let (h, d) = (shared.spec.action_horizon, shared.spec.action_dim);
            let value = map(vec![
                ("actions", f32_array(&[h, d], &actions)),
                (
                    "server_timing",
                    map(vec![
                        ("infer_ms", Value::F64(timing.infer_ms)),
                        ("queue_ms", Value::F64(timing.queue_ms)),
                        ("batch", Value::from(timing.batch as u64)),
                    ]),
                ),
            ]);
            Message::Binary(msgpack::encode(&value).into())
        }
        Ok(Err(message)) => Message::Text(message.into()),
        Err(_) => Message::Text("oflow serve: the inference thread dropped the request".into()),
    })
}
