//! The websocket server: accept loop, `GET /healthz`, the API-key check, one task per
//! connection, and graceful shutdown. Each connection gets the metadata as its first binary
//! message, then answers each binary observation with a binary reply or a text error and goes
//! on serving. Inference itself runs on the [`crate::worker`] thread.

use std::collections::VecDeque;
use std::future::Future;
use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};
use tokio::task::JoinSet;
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::protocol::frame::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message};

use crate::ServerError;
use crate::closing::{self, ClientStream, Linger, LingerEnd};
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
    /// After the server closes a connection (1009, 1002, 1007, 1001, or an HTTP 401/426), how
    /// long and how many bytes it keeps reading what the client still sends, waiting for the
    /// client's close frame or EOF before closing the socket (default 5 s, 256 MiB). Closing
    /// earlier leaves unread bytes, and the kernel then resets the connection, which can
    /// reach the client before our close frame does.
    pub linger: Linger,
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
            linger: Linger {
                time: Duration::from_secs(5),
                bytes: 256 << 20,
            },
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
    /// Server-initiated closes whose drain ended at a bound or a read error instead of the
    /// client's close frame or EOF: those clients may have seen a reset.
    pub cut_closes: u64,
}

#[derive(Default)]
struct Counters {
    connections: AtomicU64,
    requests: AtomicU64,
    errors: AtomicU64,
    unauthorized: AtomicU64,
    cut_closes: AtomicU64,
}

struct Shared {
    spec: InputSpec,
    keys: KeyMap,
    api_key: Option<String>,
    metadata: Vec<u8>,
    ws_config: WebSocketConfig,
    linger: Linger,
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
        linger: config.linger,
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
        cut_closes: shared.counters.cut_closes.load(Ordering::Relaxed),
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

/// The value of header `name` (lowercase) in an HTTP head.
fn header<'a>(head: &'a str, name: &str) -> Option<&'a str> {
    head.split("\r\n").skip(1).find_map(|line| {
        let (key, value) = line.split_once(':')?;
        key.trim().eq_ignore_ascii_case(name).then(|| value.trim())
    })
}

/// Write a complete plain-text HTTP response, then drain (see [`closing`]).
async fn refuse_http(
    stream: &mut TcpStream,
    status: &str,
    body: &str,
    linger: Linger,
) -> LingerEnd {
    let response = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(response.as_bytes()).await;
    closing::drain_http(stream, linger).await
}

async fn plain_http(stream: &mut TcpStream, head: &[u8], linger: Linger) {
    let (status, body) = match request_path(head).as_str() {
        "GET /healthz" | "HEAD /healthz" => ("200 OK", "OK\n"),
        _ => (
            "426 Upgrade Required",
            "oflow serve speaks websocket (openpi protocol); GET /healthz for a health check\n",
        ),
    };
    refuse_http(stream, status, body, linger).await;
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// `None` when the head carries the expected key (or none is needed), else the refusal text.
fn unauthorized(head: &[u8], expected: Option<&str>) -> Option<&'static str> {
    let expected = expected?;
    let text = String::from_utf8_lossy(head);
    let sent = header(&text, "authorization").and_then(|v| v.strip_prefix("Api-Key "));
    match sent {
        Some(s) if constant_time_eq(s.trim().as_bytes(), expected.as_bytes()) => None,
        Some(_) => Some("wrong API key\n"),
        None => {
            Some("this server needs an API key: send the header 'Authorization: Api-Key <key>'\n")
        }
    }
}

fn close(code: CloseCode, reason: &str) -> Message {
    Message::Close(Some(CloseFrame {
        code,
        reason: reason.into(),
    }))
}

/// The close code the server answers a websocket-layer error with, if any: an oversized
/// message (1009), a protocol violation (1002), a text frame that is not UTF-8 (1007). I/O
/// errors and a client that already closed get none.
fn close_for(error: &WsError) -> Option<(CloseCode, String)> {
    match error {
        WsError::Capacity(e) => Some((CloseCode::Size, format!("message too large: {e}"))),
        WsError::Protocol(
            tokio_tungstenite::tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
        ) => None,
        WsError::Protocol(e) => Some((CloseCode::Protocol, format!("protocol error: {e}"))),
        WsError::Utf8(e) => Some((CloseCode::Invalid, format!("text frame is not UTF-8: {e}"))),
        _ => None,
    }
}

/// Send our close frame, then drain until the client's close frame (RFC 6455 §7.1.1), so it
/// always reads the close code instead of a reset.
async fn close_and_drain(
    mut ws: WebSocketStream<ClientStream>,
    code: CloseCode,
    reason: &str,
    shared: &Shared,
) {
    // A close reason is limited to 123 bytes (a control frame carries at most 125).
    let mut reason = reason.to_string();
    while reason.len() > 123 {
        reason.pop();
    }
    let sent = tokio::time::timeout(shared.linger.time, ws.send(close(code, &reason))).await;
    let end = match sent {
        Ok(Ok(())) => closing::drain(ws.get_mut(), shared.linger).await,
        _ => LingerEnd::ReadError,
    };
    shared.count_close(end);
}

/// After a websocket-layer error: close with its code (and drain) when it has one.
async fn close_after_error(ws: WebSocketStream<ClientStream>, error: &WsError, shared: &Shared) {
    if let Some((code, reason)) = close_for(error) {
        close_and_drain(ws, code, &reason, shared).await;
    }
}

impl Shared {
    /// Count a server-initiated close whose drain did not end cleanly.
    fn count_close(&self, end: LingerEnd) {
        if !end.is_clean() {
            self.counters.cut_closes.fetch_add(1, Ordering::Relaxed);
        }
    }
}

async fn connection(mut stream: TcpStream, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let head = match tokio::time::timeout(Duration::from_secs(30), read_head(&mut stream)).await {
        Ok(Ok(head)) => head,
        Ok(Err(e)) if e.kind() == io::ErrorKind::InvalidData => {
            refuse_http(
                &mut stream,
                "431 Request Header Fields Too Large",
                "the HTTP request head is over 16 KiB\n",
                shared.linger,
            )
            .await;
            return;
        }
        _ => return,
    };
    if !is_upgrade(&head) {
        plain_http(&mut stream, &head, shared.linger).await;
        return;
    }
    // Checked here rather than in the websocket handshake, so the refusal can be followed by a
    // drain like every other server-initiated close.
    if let Some(message) = unauthorized(&head, shared.api_key.as_deref()) {
        shared.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
        let end = refuse_http(&mut stream, "401 Unauthorized", message, shared.linger).await;
        shared.count_close(end);
        return;
    }
    let stream = ClientStream::new(head, stream);
    let mut ws =
        match tokio_tungstenite::accept_async_with_config(stream, Some(shared.ws_config)).await {
            Ok(ws) => ws,
            Err(_) => return,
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
                    Some(Err(e)) => return close_after_error(ws, &e, &shared).await,
                    None => return,
                },
                _ = stop.changed() => {
                    close_and_drain(ws, CloseCode::Away, "server shutting down", &shared).await;
                    return;
                }
            },
        };
        let reply = match message {
            Message::Binary(bytes) => match answer(&bytes, &shared, &mut ws, &mut pending).await {
                Answer::Reply(reply) => reply,
                Answer::ClientGone => return finish_client_close(ws, &shared).await,
                Answer::Failed(e) => return close_after_error(ws, &e, &shared).await,
            },
            Message::Text(_) => Message::Text(
                "oflow serve: expected a binary msgpack observation, got a text frame".into(),
            ),
            Message::Close(_) => return finish_client_close(ws, &shared).await,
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

/// The client sent its close frame: send the reply the websocket layer has queued, then close
/// the socket (the server closes TCP first, RFC 6455 §7.1.1).
async fn finish_client_close(mut ws: WebSocketStream<ClientStream>, shared: &Shared) {
    let _ = tokio::time::timeout(shared.linger.time, ws.close(None)).await;
}

/// What became of one observation.
enum Answer {
    /// The reply to send: actions, or a text error.
    Reply(Message),
    /// The client closed or vanished while the model worked.
    ClientGone,
    /// Reading the client failed while the model worked (an oversized message, say).
    Failed(WsError),
}

/// Check, queue and await one observation, reading the client meanwhile.
async fn answer(
    bytes: &[u8],
    shared: &Shared,
    ws: &mut WebSocketStream<ClientStream>,
    pending: &mut VecDeque<Message>,
) -> Answer {
    let observation = match msgpack::decode_request(bytes)
        .and_then(|items| protocol::observation(&items, &shared.spec, &shared.keys))
    {
        Ok(o) => o,
        Err(e) => return Answer::Reply(Message::Text(e.to_string().into())),
    };
    let (reply_tx, mut reply_rx) = oneshot::channel::<Reply>();
    let job = Job {
        observation,
        arrived: Instant::now(),
        reply: reply_tx,
    };
    if shared.jobs.send(job).is_err() {
        return Answer::Reply(Message::Text(
            "oflow serve: the inference thread has stopped".into(),
        ));
    }
    // Keep reading while the model works, so pings are answered and a close is noticed.
    let reply = loop {
        tokio::select! {
            r = &mut reply_rx => break r,
            m = ws.next() => match m {
                Some(Ok(Message::Close(_))) | None => return Answer::ClientGone,
                Some(Err(e)) => return Answer::Failed(e),
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                Some(Ok(other)) => pending.push_back(other),
            },
        }
    };
    Answer::Reply(match reply {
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
