//! The server over real sockets, with a scripted backend: metadata, round trips, every error
//! path (the connection keeps serving), the API key, /healthz, batching and its isolation of a
//! bad request, message-size bounds, pings during a slow call, and graceful shutdown.

use std::io::{Read, Write};
use std::sync::{Arc, Mutex};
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

/// Returns state[0] + k for action k; fails for the prompt "fail"; sleeps `delay`.
#[derive(Clone)]
struct Scripted {
    delay: Duration,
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
        std::thread::sleep(self.delay);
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

async fn start(config: ServerConfig, delay: Duration) -> Server {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let batches = Arc::new(Mutex::new(Vec::new()));
    let backend = Scripted {
        delay,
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
    let server = start(ServerConfig::default(), Duration::ZERO).await;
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
    let server = start(config, Duration::ZERO).await;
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
    let config = ServerConfig {
        batching: Batching {
            max_batch: 8,
            window: Duration::from_millis(200),
        },
        ..Default::default()
    };
    let server = start(config, Duration::from_millis(20)).await;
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
    let server = start(config, Duration::ZERO).await;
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
    actions(&ask(&mut good, observation(0.0, "go")).await);
    let _ = server.stop.unwrap().send(());
    server.task.await.unwrap().unwrap();
}

#[tokio::test]
async fn pings_are_answered_during_a_slow_call_and_shutdown_is_graceful() {
    let server = start(ServerConfig::default(), Duration::from_millis(300)).await;
    let mut ws = connect(server.port, None).await.unwrap();
    ws.send(Message::Binary(observation(3.0, "go").into()))
        .await
        .unwrap();
    ws.send(Message::Ping(b"alive".to_vec().into()))
        .await
        .unwrap();
    // The pong arrives before the slow reply.
    let first = tokio::time::timeout(Duration::from_millis(200), ws.next())
        .await
        .expect("pong while the model works")
        .unwrap()
        .unwrap();
    assert!(matches!(first, Message::Pong(_)), "{first:?}");
    // Shut down while the request is in flight: it is still answered, then closed with 1001.
    let _ = server.stop.unwrap().send(());
    let reply = loop {
        match ws.next().await.unwrap().unwrap() {
            Message::Binary(b) => break Message::Binary(b),
            Message::Pong(_) | Message::Ping(_) => continue,
            other => panic!("expected the in-flight reply, got {other:?}"),
        }
    };
    assert_eq!(actions(&reply)[0], 3.0);
    match ws.next().await.unwrap().unwrap() {
        Message::Close(Some(frame)) => assert_eq!(frame.code, CloseCode::Away),
        other => panic!("expected close 1001, got {other:?}"),
    }
    let summary = server.task.await.unwrap().unwrap();
    assert_eq!(summary.requests, 1);
    // The port no longer accepts.
    assert!(
        TcpStream::connect(("127.0.0.1", server.port))
            .await
            .is_err()
    );
}
