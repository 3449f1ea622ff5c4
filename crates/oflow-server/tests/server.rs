//! The server over real sockets, with a scripted backend: metadata, round trips, every error
//! path (the connection keeps serving), the API key, /healthz, batching and its isolation of a
//! bad request, message-size bounds, pings during a slow call, and graceful shutdown.
//!
//! No check here depends on how fast the machine is: a slow call is a gate the test opens, a
//! batch is closed by its size, and every server-initiated close is checked from a raw client
//! that keeps sending while the server closes (the race that turns a close frame into a reset).

use std::io::{Read, Write};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use oflow_server::msgpack::{self, Item, map, ndarray, str_value};
use oflow_server::{Backend, Batching, InputSpec, Observation, ServerConfig};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Error as WsError, Message, http};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// A door the backend waits at until the test opens it.
#[derive(Default)]
struct Gate {
    open: Mutex<bool>,
    opened: Condvar,
}

impl Gate {
    fn open(&self) {
        *self.open.lock().unwrap() = true;
        self.opened.notify_all();
    }
    fn wait(&self) {
        let mut open = self.open.lock().unwrap();
        while !*open {
            open = self.opened.wait(open).unwrap();
        }
    }
}

/// Returns state[0] + k for action k; fails for the prompt "fail"; waits at `gate` if any.
#[derive(Clone)]
struct Scripted {
    gate: Option<Arc<Gate>>,
    batches: Arc<Mutex<Vec<usize>>>,
}

const H: usize = 4;
const D: usize = 2;

impl Backend for Scripted {
    fn spec(&self) -> InputSpec {
        InputSpec {
            action_horizon: H,
            action_dim: D,
            state_dim: 3,
            image_size: Some([4, 6]),
            preferred_image_size: [4, 6],
            info: vec![("variant".into(), "scripted".into())],
        }
    }

    fn infer(&mut self, batch: &[Observation], _seed: u64) -> Result<Vec<Vec<f32>>, String> {
        self.batches.lock().unwrap().push(batch.len());
        if let Some(gate) = &self.gate {
            gate.wait();
        }
        if batch.iter().any(|o| o.prompt == "fail") {
            return Err("the scripted model refuses 'fail'".into());
        }
        Ok(batch
            .iter()
            .map(|o| (0..H * D).map(|k| o.state[0] + k as f32).collect())
            .collect())
    }
}

fn observation(state0: f32, prompt: &str) -> Vec<u8> {
    let state: Vec<u8> = [state0, 0.0, 0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    msgpack::encode(&map(vec![
        ("observation/image", ndarray("|u1", &[4, 6, 3], vec![9; 72])),
        ("observation/state", ndarray("<f4", &[3], state)),
        ("prompt", str_value(prompt)),
    ]))
}

struct Server {
    port: u16,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<oflow_server::ServeSummary, oflow_server::ServerError>>,
    batches: Arc<Mutex<Vec<usize>>>,
}

async fn start(config: ServerConfig, gate: Option<Arc<Gate>>) -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let batches = Arc::new(Mutex::new(Vec::new()));
    let backend = Scripted {
        gate,
        batches: batches.clone(),
    };
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(oflow_server::serve(listener, backend, config, async {
        let _ = rx.await;
    }));
    Server {
        port,
        stop: Some(tx),
        task,
        batches,
    }
}

async fn connect(port: u16, key: Option<&str>) -> Result<Ws, WsError> {
    let mut request = format!("ws://127.0.0.1:{port}")
        .into_client_request()
        .unwrap();
    if let Some(k) = key {
        request.headers_mut().insert(
            http::header::AUTHORIZATION,
            format!("Api-Key {k}").parse().unwrap(),
        );
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(request).await?;
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(_) => Ok(ws),
        other => panic!("expected binary metadata first, got {other:?}"),
    }
}

async fn ask(ws: &mut Ws, body: Vec<u8>) -> Message {
    ws.send(Message::Binary(body.into())).await.unwrap();
    loop {
        match ws.next().await.unwrap().unwrap() {
            m @ (Message::Binary(_) | Message::Text(_) | Message::Close(_)) => return m,
            _ => continue,
        }
    }
}

fn actions(m: &Message) -> Vec<f32> {
    let Message::Binary(b) = m else {
        panic!("expected actions, got {m:?}")
    };
    let items = msgpack::decode_request(b).unwrap();
    let Item::Array(a) = &items["actions"] else {
        panic!("no actions array: {items:?}")
    };
    assert_eq!(a.shape, vec![H, D]);
    a.to_f32()
}

fn text(m: &Message) -> String {
    match m {
        Message::Text(t) => t.to_string(),
        other => panic!("expected a text error, got {other:?}"),
    }
}

#[tokio::test]
async fn metadata_round_trip_and_errors_keep_the_connection() {
    let server = start(ServerConfig::default(), None).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://127.0.0.1:{}", server.port))
        .await
        .unwrap();
    let Message::Binary(meta) = ws.next().await.unwrap().unwrap() else {
        panic!("metadata must be binary")
    };
    let meta = msgpack::decode_request(&meta).unwrap();
    assert_eq!(meta["action_horizon"], Item::Number(H as f64));
    assert_eq!(meta["action_dim"], Item::Number(D as f64));
    assert_eq!(
        meta["observation/prompt/dtype"],
        Item::Str("str".into()),
        "{meta:?}"
    );
    assert_eq!(
        meta["observation/observation/image/shape"],
        Item::List(vec![4.0, 6.0, 3.0])
    );

    let a = actions(&ask(&mut ws, observation(2.0, "go")).await);
    assert_eq!(a, (0..8).map(|k| 2.0 + k as f32).collect::<Vec<_>>());

    let bad: Vec<(Vec<u8>, &str)> = vec![
        (vec![0x93, 0x01], "malformed request"),
        (
            msgpack::encode(&map(vec![("prompt", str_value("go"))])),
            "'observation/image' is missing",
        ),
        (
            msgpack::encode(&map(vec![
                ("observation/image", ndarray("|u1", &[6, 4, 3], vec![0; 72])),
                ("observation/state", ndarray("<f4", &[3], vec![0; 12])),
                ("prompt", str_value("go")),
            ])),
            "expected a uint8 array of shape [4, 6, 3], got a uint8 array of shape [6, 4, 3]",
        ),
        (
            msgpack::encode(&map(vec![
                ("observation/image", ndarray("|u1", &[4, 6, 3], vec![0; 72])),
                ("observation/state", ndarray("<f4", &[3], vec![0; 8])),
                ("prompt", str_value("go")),
            ])),
            "'data' has 8 bytes",
        ),
        (observation(0.0, "fail"), "refuses 'fail'"),
    ];
    for (body, needle) in bad {
        let t = text(&ask(&mut ws, body).await);
        assert!(t.contains(needle), "{t:?} should contain {needle:?}");
        // Still serving.
        actions(&ask(&mut ws, observation(1.0, "go")).await);
    }
    ws.send(Message::Text("hello".into())).await.unwrap();
    assert!(text(&ws.next().await.unwrap().unwrap()).contains("binary"));
    actions(&ask(&mut ws, observation(1.0, "go")).await);

    drop(ws);
    let _ = server.stop.unwrap().send(());
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.connections, 1);
    assert_eq!(summary.requests, 7);
    assert_eq!(summary.errors, 6);
}

#[tokio::test]
async fn api_key_and_healthz() {
    let config = ServerConfig {
        api_key: Some("s3cret".into()),
        ..Default::default()
    };
    let server = start(config, None).await;
    for key in [None, Some("wrong")] {
        match connect(server.port, key).await {
            Err(WsError::Http(r)) => assert_eq!(r.status(), http::StatusCode::UNAUTHORIZED),
            other => panic!("expected 401 for {key:?}, got {:?}", other.map(|_| ())),
        }
    }
    let mut ws = connect(server.port, Some("s3cret")).await.unwrap();
    actions(&ask(&mut ws, observation(0.5, "go")).await);

    // Health check without a key, over plain HTTP.
    let port = server.port;
    let body = tokio::task::spawn_blocking(move || {
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        out
    })
    .await
    .unwrap();
    assert!(
        body.starts_with("HTTP/1.1 200 OK") && body.ends_with("OK\n"),
        "{body}"
    );
    drop(ws);
    let _ = server.stop.unwrap().send(());
    assert_eq!(server.task.await.unwrap().unwrap().unauthorized, 2);
}

#[tokio::test]
async fn simultaneous_requests_batch_and_a_bad_one_fails_alone() {
    // The batch closes when it is full, so the long window never runs out on a slow machine.
    let config = ServerConfig {
        batching: Batching {
            max_batch: 4,
            window: Duration::from_secs(30),
        },
        ..Default::default()
    };
    let server = start(config, None).await;
    let mut clients = Vec::new();
    for i in 0..4 {
        let mut ws = connect(server.port, None).await.unwrap();
        clients.push(tokio::spawn(async move {
            let prompt = if i == 3 { "fail" } else { "go" };
            ask(&mut ws, observation(10.0 * i as f32, prompt)).await
        }));
    }
    let mut replies = Vec::new();
    for c in clients {
        replies.push(c.await.unwrap());
    }
    for (i, r) in replies.iter().enumerate().take(3) {
        assert_eq!(
            actions(r)[0],
            10.0 * i as f32,
            "each client gets its own chunk"
        );
    }
    assert!(text(&replies[3]).contains("refuses"));
    let batches = server.batches.lock().unwrap().clone();
    // One call for all four (it fails), then one call per request.
    assert_eq!(batches, vec![4, 1, 1, 1, 1], "{batches:?}");
    let _ = server.stop.unwrap().send(());
    server.task.await.unwrap().unwrap();
}

#[tokio::test]
async fn oversized_message_closes_with_1009_and_others_go_on() {
    let config = ServerConfig {
        max_message_bytes: 4096,
        ..Default::default()
    };
    let server = start(config, None).await;
    let mut good = connect(server.port, None).await.unwrap();
    let mut big = connect(server.port, None).await.unwrap();
    let huge = msgpack::encode(&map(vec![(
        "padding",
        ndarray("|u1", &[10_000], vec![0; 10_000]),
    )]));
    match ask(&mut big, huge).await {
        Message::Close(Some(frame)) => assert_eq!(frame.code, CloseCode::Size),
        other => panic!("expected close 1009, got {other:?}"),
    }
    // The client's close reply completes the handshake, then the server closes the socket.
    assert!(big.next().await.is_none());
    actions(&ask(&mut good, observation(0.0, "go")).await);
    let _ = server.stop.unwrap().send(());
    close_handshake(&mut good, CloseCode::Away).await;
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.cut_closes, 0, "{summary:?}");
}

/// Read up to the server's close frame (its code must be `code`), answer it, and see the
/// server close the socket.
async fn close_handshake(ws: &mut Ws, code: CloseCode) {
    loop {
        match ws.next().await {
            Some(Ok(Message::Close(Some(frame)))) => {
                assert_eq!(frame.code, code);
                break;
            }
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("expected close {code}, got {other:?}"),
        }
    }
    assert!(
        ws.next().await.is_none(),
        "the server closes after the handshake"
    );
}

/// A websocket client on a blocking socket that writes exactly what the test says, and a
/// thread that reads everything the server sends until EOF or an error.
struct RawClient {
    stream: std::net::TcpStream,
    reader: std::thread::JoinHandle<(Vec<u8>, std::io::Result<()>)>,
}

const UPGRADE: &str = "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n\
                       Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\
                       Sec-WebSocket-Version: 13\r\n";

/// Read the HTTP response head byte by byte, so no frame byte is taken with it.
fn read_response_head(stream: &mut std::net::TcpStream) -> String {
    let mut head = Vec::new();
    let mut byte = [0u8];
    while !head.ends_with(b"\r\n\r\n") {
        stream.read_exact(&mut byte).unwrap();
        head.push(byte[0]);
    }
    String::from_utf8(head).unwrap()
}

impl RawClient {
    fn connect(port: u16) -> Self {
        let mut stream = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
        stream
            .write_all(format!("{UPGRADE}\r\n").as_bytes())
            .unwrap();
        let head = read_response_head(&mut stream);
        assert!(head.starts_with("HTTP/1.1 101"), "{head}");
        let mut read_half = stream.try_clone().unwrap();
        let reader = std::thread::spawn(move || {
            let mut got = Vec::new();
            let mut buf = vec![0u8; 1 << 16];
            loop {
                match read_half.read(&mut buf) {
                    Ok(0) => return (got, Ok(())),
                    Ok(n) => got.extend_from_slice(&buf[..n]),
                    Err(e) => return (got, Err(e)),
                }
            }
        });
        Self { stream, reader }
    }

    /// A masked client frame header (the zero mask leaves the payload as written).
    fn header(opcode: u8, len: usize) -> Vec<u8> {
        let mut h = vec![0x80 | opcode];
        match len {
            0..=125 => h.push(0x80 | len as u8),
            126..=0xffff => {
                h.push(0x80 | 126);
                h.extend_from_slice(&(len as u16).to_be_bytes());
            }
            _ => {
                h.push(0x80 | 127);
                h.extend_from_slice(&(len as u64).to_be_bytes());
            }
        }
        h.extend_from_slice(&[0; 4]);
        h
    }

    /// One binary frame of `len` bytes, written in `chunk`-byte writes with `pause` between
    /// them, then our close frame (1000). The first error ends the writing.
    fn send_then_close(
        &mut self,
        len: usize,
        chunk: usize,
        pause: Duration,
        after_first: Option<std::sync::mpsc::Sender<()>>,
    ) -> std::io::Result<()> {
        self.stream.write_all(&Self::header(0x2, len))?;
        let zeros = vec![0u8; chunk];
        let mut left = len;
        let mut first = after_first;
        while left > 0 {
            let n = left.min(chunk);
            self.stream.write_all(&zeros[..n])?;
            left -= n;
            if let Some(tx) = first.take() {
                tx.send(()).unwrap();
            }
            if !pause.is_zero() {
                std::thread::sleep(pause);
            }
        }
        let mut close = Self::header(0x8, 2);
        close.extend_from_slice(&1000u16.to_be_bytes());
        self.stream.write_all(&close)
    }

    /// What the server sent, as (opcode, payload) frames, and how the reading ended.
    fn finish(self) -> (Vec<(u8, Vec<u8>)>, std::io::Result<()>) {
        let (bytes, end) = self.reader.join().unwrap();
        let mut frames = Vec::new();
        let mut at = 0;
        while at + 2 <= bytes.len() {
            let opcode = bytes[at] & 0x0f;
            let (len, skip) = match bytes[at + 1] & 0x7f {
                126 => (
                    u16::from_be_bytes([bytes[at + 2], bytes[at + 3]]) as usize,
                    4,
                ),
                127 => (
                    u64::from_be_bytes(bytes[at + 2..at + 10].try_into().unwrap()) as usize,
                    10,
                ),
                n => (n as usize, 2),
            };
            frames.push((opcode, bytes[at + skip..at + skip + len].to_vec()));
            at += skip + len;
        }
        assert_eq!(
            at,
            bytes.len(),
            "the server's bytes end at a frame boundary"
        );
        (frames, end)
    }
}

/// The client finished writing, read the metadata and then the close frame with `code`, and
/// saw EOF (no reset).
fn assert_clean_close(
    what: &str,
    sent: std::io::Result<()>,
    frames: &[(u8, Vec<u8>)],
    end: &std::io::Result<()>,
    code: u16,
) {
    assert!(sent.is_ok(), "{what}: writing failed: {sent:?}");
    assert!(end.is_ok(), "{what}: the read ended in {end:?}, not EOF");
    assert_eq!(
        frames.len(),
        2,
        "{what}: metadata and close, got {frames:?}"
    );
    assert_eq!(frames[0].0, 0x2, "{what}: metadata first");
    assert_eq!(frames[1].0, 0x8, "{what}: then a close frame");
    assert_eq!(
        u16::from_be_bytes([frames[1].1[0], frames[1].1[1]]),
        code,
        "{what}: close code"
    );
}

/// The race behind a flaky CI run: the client is still sending a message many times the limit
/// when the server gives up on it. The server must send 1009 and read on until the client's
/// close frame, so the client always reads 1009 and then EOF, never a reset. Repeated, fast
/// (one write) and slow (small writes with pauses).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversized_message_always_reaches_the_client_as_1009_never_as_a_reset() {
    let limit = 64 << 10;
    let config = ServerConfig {
        max_message_bytes: limit,
        ..Default::default()
    };
    let server = start(config, None).await;
    let port = server.port;
    let runs: Vec<(usize, usize, Duration)> =
        std::iter::repeat_n((40 * limit, 40 * limit, Duration::ZERO), 12)
            .chain(std::iter::repeat_n(
                (16 * limit, 8 << 10, Duration::from_millis(2)),
                3,
            ))
            .collect();
    for (i, (len, chunk, pause)) in runs.into_iter().enumerate() {
        let (sent, frames, end) = tokio::task::spawn_blocking(move || {
            let mut client = RawClient::connect(port);
            let sent = client.send_then_close(len, chunk, pause, None);
            let (frames, end) = client.finish();
            (sent, frames, end)
        })
        .await
        .unwrap();
        let what = format!("run {i}: {len} bytes in {chunk}-byte writes");
        assert_clean_close(&what, sent, &frames, &end, 1009);
    }
    let _ = server.stop.unwrap().send(());
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.cut_closes, 0, "{summary:?}");
}

/// A client that sends more than the drain's byte bound after its message was refused is cut
/// off at the bound instead of holding the connection open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drain_after_a_close_is_bounded() {
    let config = ServerConfig {
        max_message_bytes: 4 << 10,
        linger: oflow_server::Linger {
            time: Duration::from_secs(30),
            bytes: 256 << 10,
        },
        ..Default::default()
    };
    let server = start(config, None).await;
    let port = server.port;
    let (sent, end) = tokio::task::spawn_blocking(move || {
        let mut client = RawClient::connect(port);
        let sent = client.send_then_close(64 << 20, 1 << 20, Duration::ZERO, None);
        let (_, end) = client.finish();
        (sent, end)
    })
    .await
    .unwrap();
    assert!(sent.is_err(), "64 MiB cannot all go into a 256 KiB drain");
    let _ = end;
    let _ = server.stop.unwrap().send(());
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.cut_closes, 1, "{summary:?}");
}

/// Shutdown while a client is in the middle of a large (allowed) message: it still reads 1001
/// and then EOF.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_mid_message_reaches_the_client_as_1001() {
    let server = start(ServerConfig::default(), None).await;
    let port = server.port;
    let (started_tx, started_rx) = std::sync::mpsc::channel();
    let client = tokio::task::spawn_blocking(move || {
        let mut client = RawClient::connect(port);
        let sent = client.send_then_close(
            4 << 20,
            64 << 10,
            Duration::from_millis(2),
            Some(started_tx),
        );
        let (frames, end) = client.finish();
        (sent, frames, end)
    });
    tokio::task::spawn_blocking(move || started_rx.recv().unwrap())
        .await
        .unwrap();
    let _ = server.stop.unwrap().send(());
    let (sent, frames, end) = client.await.unwrap();
    assert_clean_close("shutdown", sent, &frames, &end, 1001);
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.cut_closes, 0, "{summary:?}");
}

/// A refused handshake with bytes behind it (frames sent before reading the answer): the client
/// reads the whole 401 and then EOF, not a reset.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_401_with_bytes_behind_the_request_is_read_whole() {
    let config = ServerConfig {
        api_key: Some("k".into()),
        ..Default::default()
    };
    let server = start(config, None).await;
    let port = server.port;
    for _ in 0..5 {
        let reply = tokio::task::spawn_blocking(move || {
            let mut s = std::net::TcpStream::connect(("127.0.0.1", port))?;
            let mut request = format!("{UPGRADE}\r\n").into_bytes();
            request.extend(vec![0u8; 4 << 20]);
            s.write_all(&request)?;
            s.shutdown(std::net::Shutdown::Write)?;
            let mut out = Vec::new();
            s.read_to_end(&mut out)?;
            Ok::<_, std::io::Error>(String::from_utf8(out).unwrap())
        })
        .await
        .unwrap();
        let reply = reply.expect("all 4 MiB written, then the whole 401 and EOF, not a reset");
        assert!(reply.starts_with("HTTP/1.1 401"), "{reply}");
        assert!(
            reply.ends_with("'Authorization: Api-Key <key>'\n"),
            "{reply}"
        );
    }
    let _ = server.stop.unwrap().send(());
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(
        (summary.unauthorized, summary.cut_closes),
        (5, 0),
        "{summary:?}"
    );
}

#[tokio::test]
async fn pings_are_answered_during_a_slow_call_and_shutdown_is_graceful() {
    let gate = Arc::new(Gate::default());
    let server = start(ServerConfig::default(), Some(gate.clone())).await;
    let mut ws = connect(server.port, None).await.unwrap();
    ws.send(Message::Binary(observation(3.0, "go").into()))
        .await
        .unwrap();
    ws.send(Message::Ping(b"alive".to_vec().into()))
        .await
        .unwrap();
    // The pong arrives while the model is held at the gate.
    let first = ws.next().await.unwrap().unwrap();
    assert!(matches!(first, Message::Pong(_)), "{first:?}");
    // Shut down while the request is in flight: it is still answered, then closed with 1001.
    let _ = server.stop.unwrap().send(());
    gate.open();
    let reply = loop {
        match ws.next().await.unwrap().unwrap() {
            Message::Binary(b) => break Message::Binary(b),
            Message::Pong(_) | Message::Ping(_) => continue,
            other => panic!("expected the in-flight reply, got {other:?}"),
        }
    };
    assert_eq!(actions(&reply)[0], 3.0);
    close_handshake(&mut ws, CloseCode::Away).await;
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!((summary.requests, summary.cut_closes), (1, 0));
    // The port no longer accepts.
    assert!(
        TcpStream::connect(("127.0.0.1", server.port))
            .await
            .is_err()
    );
}
