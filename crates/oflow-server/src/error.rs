//! Errors: [`ProtocolError`] is what a client did wrong (its text is sent back as a text
//! frame and the connection keeps serving); [`ServerError`] is what stops the server.

/// A request the server cannot use. The message names the key and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    /// The bytes are not one msgpack map.
    #[error(
        "malformed request: {message} (expected one msgpack map, as openpi-client's msgpack_numpy.packb writes)"
    )]
    NotMsgpack {
        /// What the decoder saw.
        message: String,
    },
    /// An entry that is not valid msgpack-numpy.
    #[error("observation key '{key}': {message}")]
    Malformed {
        /// The client key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A key the policy needs is absent.
    #[error("observation key '{key}' is missing: expected {expected} (keys present: {present})")]
    Missing {
        /// The client key.
        key: String,
        /// What the key should hold.
        expected: String,
        /// The keys the request has.
        present: String,
    },
    /// A key with the wrong type, dtype or shape.
    #[error("observation key '{key}': expected {expected}, got {found}")]
    Wrong {
        /// The client key.
        key: String,
        /// What the key should hold.
        expected: String,
        /// What it holds.
        found: String,
    },
}

/// Why the server stopped or could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// A socket operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was being done (binding 127.0.0.1:8000, ...).
        what: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The inference thread ended abnormally.
    #[error("the inference thread panicked: {0}")]
    Worker(String),
}
