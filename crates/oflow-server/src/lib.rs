//! `oflow-server`: serve a policy over the openpi websocket protocol, so the benchmark clients
//! researchers already use (`openpi-client`'s `WebsocketClientPolicy`, and every LIBERO,
//! DROID or MetaWorld script built on it) drive an oflow policy unchanged.
//!
//! The protocol: on connect the server sends one binary msgpack message of metadata
//! (`action_horizon`, `action_dim`, and `observation`: each expected client key with its
//! `dtype` and `shape`). Each request is a binary msgpack-numpy observation; each reply is
//! `{"actions": float32 [H, D], "server_timing": {...}}`, or a text frame naming what was wrong
//! with the request, after which the connection keeps serving. `GET /healthz` answers `OK`.
//! See [`msgpack`] for the array encoding (marker keys are msgpack bin).
//!
//! What it does not do: load or train models (it serves any [`Backend`]; [`PolicyBackend`]
//! wraps an [`oflow_policy::Policy`]), TLS (put a reverse proxy in front), or read argv and the
//! environment (the `oflow serve` command does).
//!
//! ```
//! use oflow_server::msgpack::{decode_request, encode, f32_array, map, Item};
//!
//! // A reply as the server writes it, read back by the same decoder the server uses.
//! let bytes = encode(&map(vec![("actions", f32_array(&[2, 1], &[0.5, -0.5]))]));
//! let items = decode_request(&bytes).unwrap();
//! let Item::Array(actions) = &items["actions"] else { panic!() };
//! assert_eq!(actions.shape, vec![2, 1]);
//! assert_eq!(actions.to_f32(), vec![0.5, -0.5]);
//! ```

mod closing;
mod error;
pub mod msgpack;
mod policy_backend;
pub mod protocol;
mod server;
mod worker;

pub use closing::Linger;
pub use error::{ProtocolError, ServerError};
pub use policy_backend::PolicyBackend;
pub use protocol::{InputSpec, KeyMap, Observation};
pub use server::{ServeSummary, ServerConfig, serve, shutdown_signal};
pub use worker::{Backend, Batching, Reply, Timing};
