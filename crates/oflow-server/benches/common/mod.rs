//! What the server benches share: a valid request for a policy's inputs.

use oflow_server::InputSpec;
use oflow_server::msgpack::{self, map, ndarray, str_value};

/// A msgpack-numpy observation the server accepts for `spec`, with `state_len` state values
/// (the spec's `state_dim` for a valid request).
pub fn request_with_state(spec: &InputSpec, state_len: usize) -> Vec<u8> {
    let [h, w] = spec.image_size.unwrap_or(spec.preferred_image_size);
    let image: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
    let state: Vec<u8> = (0..state_len)
        .flat_map(|i| (0.1 * i as f32).to_le_bytes())
        .collect();
    msgpack::encode(&map(vec![
        ("observation/image", ndarray("|u1", &[h, w, 3], image)),
        ("observation/state", ndarray("<f4", &[state_len], state)),
        ("prompt", str_value("push the red block to the goal")),
    ]))
}

/// A valid request for `spec`.
pub fn request(spec: &InputSpec) -> Vec<u8> {
    request_with_state(spec, spec.state_dim)
}
