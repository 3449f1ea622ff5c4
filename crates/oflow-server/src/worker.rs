//! The inference thread: one thread owns the model (inference is CPU- or GPU-bound, not
//! async), takes requests from every connection through a channel, and optionally gathers the
//! requests that arrive within a short window into one batched call. Replies go back through
//! one-shot channels. A failed batch is retried request by request, so one client's bad input
//! never fails another client's request.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::protocol::{InputSpec, Observation};

/// A model the server can serve.
pub trait Backend {
    /// The input and output contract.
    fn spec(&self) -> InputSpec;

    /// One action chunk (`action_horizon × action_dim` values, row-major) per observation.
    /// `seed` fixes the sampling noise of the whole batch.
    ///
    /// # Errors
    /// A message for the client (it is sent as a text frame).
    fn infer(&mut self, batch: &[Observation], seed: u64) -> Result<Vec<Vec<f32>>, String>;
}

/// Server-side timing of one request.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    /// Milliseconds spent in the model call that served this request.
    pub infer_ms: f64,
    /// Milliseconds between arriving at the inference thread and the reply.
    pub queue_ms: f64,
    /// How many requests shared the model call.
    pub batch: usize,
}

/// A reply: the chunk and its timing, or an error message.
pub type Reply = Result<(Vec<f32>, Timing), String>;

pub(crate) struct Job {
    pub observation: Observation,
    pub arrived: Instant,
    pub reply: oneshot::Sender<Reply>,
}

/// Batching settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Batching {
    /// Most requests per model call (1: no batching).
    pub max_batch: usize,
    /// How long the first request of a batch waits for others.
    pub window: Duration,
}

impl Default for Batching {
    fn default() -> Self {
        Self {
            max_batch: 1,
            window: Duration::from_millis(2),
        }
    }
}

/// Run the loop until every sender is dropped. Batches are grouped by image size, because
/// a model call takes one size.
pub(crate) fn run<B: Backend>(
    mut backend: B,
    jobs: mpsc::Receiver<Job>,
    batching: Batching,
    seed: u64,
) {
    let mut calls: u64 = 0;
    while let Ok(first) = jobs.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + batching.window;
        let mut held = None;
        while batch.len() < batching.max_batch.max(1) {
            let left = deadline.saturating_duration_since(Instant::now());
            match jobs.recv_timeout(left) {
                Ok(job) => {
                    let o = &batch[0].observation;
                    if (job.observation.width, job.observation.height) == (o.width, o.height) {
                        batch.push(job);
                    } else {
                        held = Some(job);
                        break;
                    }
                }
                Err(_) => break,
            }
        }
        serve_batch(&mut backend, batch, seed, &mut calls);
        if let Some(job) = held {
            serve_batch(&mut backend, vec![job], seed, &mut calls);
        }
    }
}

fn serve_batch<B: Backend>(backend: &mut B, batch: Vec<Job>, seed: u64, calls: &mut u64) {
    // Clients that hung up while queued need no answer.
    let batch: Vec<Job> = batch.into_iter().filter(|j| !j.reply.is_closed()).collect();
    if batch.is_empty() {
        return;
    }
    // The observations go to the model as they are; only the reply ends stay behind.
    let (observations, waiters): (Vec<Observation>, Vec<_>) = batch
        .into_iter()
        .map(|j| (j.observation, (j.arrived, j.reply)))
        .unzip();
    let call_seed = seed.wrapping_add(*calls);
    *calls += 1;
    let start = Instant::now();
    let result = backend.infer(&observations, call_seed);
    let infer_ms = start.elapsed().as_secs_f64() * 1e3;
    let n = waiters.len();
    match result {
        Ok(chunks) if chunks.len() == n => {
            for ((arrived, reply), chunk) in waiters.into_iter().zip(chunks) {
                let timing = Timing {
                    infer_ms,
                    queue_ms: arrived.elapsed().as_secs_f64() * 1e3,
                    batch: n,
                };
                let _ = reply.send(Ok((chunk, timing)));
            }
        }
        Ok(chunks) => {
            let message = format!(
                "internal error: the model returned {} chunks for {n} observations",
                chunks.len()
            );
            for (_, reply) in waiters {
                let _ = reply.send(Err(message.clone()));
            }
        }
        Err(message) if n == 1 => {
            let (_, reply) = waiters.into_iter().next().expect("one job");
            let _ = reply.send(Err(message));
        }
        // Find whose observation failed: each request alone gets its own answer.
        Err(_) => {
            for (observation, (arrived, reply)) in observations.into_iter().zip(waiters) {
                let job = Job {
                    observation,
                    arrived,
                    reply,
                };
                serve_batch(backend, vec![job], seed, calls);
            }
        }
    }
}
