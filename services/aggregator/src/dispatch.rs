//! Fans part batches out to the live template workers of each family and
//! gathers their results: sharded over the live instances, with a timeout,
//! and a re-send to another instance when a worker vanishes or fails.
//!
//! Workers are found by their liveliness tokens `toponet/workers/<template>/<worker>`;
//! a batch goes to `toponet/eval/<template>/<worker>` as a query.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use toponet_model::template_spn::{PartBatch, PartResults};
use toponet_proto::{Name, keys};
use toponet_runtime::wire::read_binary;
use toponet_runtime::{Health, RuntimeError};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;

/// Whole rounds over a family's live workers without an answer before a
/// shard is given up.
const MAX_FAILED_ROUNDS: u32 = 4;

/// Live workers per family, and a counter bumped on every change.
#[derive(Debug, Default)]
struct Live {
    workers: BTreeMap<String, BTreeSet<Name>>,
}

/// The fan-out of part batches.
#[derive(Debug)]
pub struct Dispatcher {
    session: zenoh::Session,
    live: Arc<Mutex<Live>>,
    changes: tokio::sync::watch::Receiver<u64>,
    timeout: Duration,
    max_parts: usize,
    next_batch: AtomicU64,
    health: Health,
    _watcher: tokio::task::JoinHandle<()>,
}

impl Drop for Dispatcher {
    fn drop(&mut self) {
        self._watcher.abort();
    }
}

impl Dispatcher {
    /// Starts following worker tokens on `session`.
    pub async fn start(
        session: zenoh::Session,
        health: Health,
        timeout: Duration,
        max_parts: usize,
    ) -> Result<Self, RuntimeError> {
        let sub = session
            .liveliness()
            .declare_subscriber(keys::worker_tokens())
            .history(true)
            .await
            .map_err(RuntimeError::zenoh)?;
        let live = Arc::new(Mutex::new(Live::default()));
        let (tx, rx) = tokio::sync::watch::channel(0u64);
        let l = Arc::clone(&live);
        let h = health.clone();
        let watcher = tokio::spawn(async move {
            let mut generation = 0;
            while let Ok(s) = sub.recv_async().await {
                let Some((template, worker)) = keys::parse_worker_token(s.key_expr().as_str())
                else {
                    h.reject("worker_token", s.key_expr().as_str());
                    continue;
                };
                {
                    let mut live = l.lock().unwrap_or_else(|e| e.into_inner());
                    let set = live.workers.entry(template.to_string()).or_default();
                    match s.kind() {
                        SampleKind::Put => {
                            tracing::info!(%template, %worker, "worker joined");
                            set.insert(worker);
                        }
                        SampleKind::Delete => {
                            tracing::info!(%template, %worker, "worker left");
                            set.remove(&worker);
                            h.incr("workers_lost");
                        }
                    }
                }
                generation += 1;
                let _ = tx.send(generation);
            }
        });
        Ok(Dispatcher {
            session,
            live,
            changes: rx,
            timeout,
            max_parts: max_parts.max(1),
            next_batch: AtomicU64::new(1),
            health,
            _watcher: watcher,
        })
    }

    /// Live workers of `template`.
    pub fn workers(&self, template: &str) -> Vec<Name> {
        let live = self.live.lock().unwrap_or_else(|e| e.into_inner());
        live.workers
            .get(template)
            .map(|s| s.iter().cloned().collect())
            .unwrap_or_default()
    }

    /// Evaluates `batch` on the live workers of its family: split into one
    /// shard per worker (at most `max_parts` parts each), all in flight at
    /// once, each re-sent elsewhere until answered.
    pub async fn evaluate(&self, batch: &PartBatch) -> Result<PartResults, RuntimeError> {
        let family = batch.template.name();
        let n = batch.template.size();
        let c = batch.num_classes as usize;
        let per = n * c;
        let parts = batch.len();
        let mut changes = self.changes();
        let mut workers = self.workers(family);
        while workers.is_empty() {
            wait_for_change(&mut changes).await?;
            workers = self.workers(family);
        }
        let shards = workers
            .len()
            .max(parts.div_ceil(self.max_parts))
            .min(parts.max(1));
        let size = parts.div_ceil(shards).max(1);
        let mut futures = Vec::new();
        for (k, chunk) in batch.log_values.chunks(size * per).enumerate() {
            let wire = toponet_proto::PartBatch::new(
                self.next_batch.fetch_add(1, Ordering::Relaxed),
                Name::new(family).expect("template names are key segments"),
                batch.num_classes,
                n as u32,
                chunk.to_vec(),
            );
            futures.push(self.shard(wire, k));
        }
        let mut out = PartResults {
            log_value: Vec::with_capacity(parts),
            log_clamped: Vec::with_capacity(parts * per),
            mpe_log_value: Vec::with_capacity(parts),
            mpe_assignment: Vec::with_capacity(parts * n),
        };
        let results = join_all(futures).await;
        for r in results {
            let r = r?;
            out.log_value.extend(r.log_value);
            out.log_clamped.extend(r.log_clamped);
            out.mpe_log_value.extend(r.mpe_log_value);
            out.mpe_assignment.extend(r.mpe_assignment);
        }
        Ok(out)
    }

    /// A receiver of worker changes that waits for the next one. Take it
    /// before reading [`Dispatcher::workers`], so no change between the
    /// read and the wait is missed. (A clone carries the version of the
    /// receiver it was cloned from, which never reads: without marking it,
    /// every `changed()` after the first token would return at once and
    /// the waits would spin.)
    fn changes(&self) -> tokio::sync::watch::Receiver<u64> {
        let mut rx = self.changes.clone();
        rx.mark_unchanged();
        rx
    }

    /// Sends one shard until some worker answers it.
    async fn shard(
        &self,
        batch: toponet_proto::PartBatch,
        index: usize,
    ) -> Result<toponet_proto::PartResults, RuntimeError> {
        let family = batch.template.as_str().to_string();
        let payload = toponet_proto::encode(&batch);
        let mut attempt = 0usize;
        let mut failed_rounds = 0u32;
        loop {
            let mut changes = self.changes();
            let workers = self.workers(&family);
            if workers.is_empty() {
                wait_for_change(&mut changes).await?;
                continue;
            }
            let worker = workers[(index + attempt) % workers.len()].clone();
            attempt += 1;
            let ask = self.ask(&batch, &worker, payload.clone());
            tokio::pin!(ask);
            let outcome = loop {
                tokio::select! {
                    r = &mut ask => break r,
                    c = changes.changed() => {
                        if c.is_err() {
                            return Err(RuntimeError::Zenoh("worker liveliness ended".into()));
                        }
                        if !self.workers(&family).contains(&worker) {
                            break Err(format!("worker {worker} vanished"));
                        }
                    }
                }
            };
            match outcome {
                Ok(r) => {
                    self.health.incr("shards");
                    return Ok(r);
                }
                Err(e) => {
                    // Another worker at once; after a whole round of them
                    // failed, wait (50 ms, doubling), and after
                    // `MAX_FAILED_ROUNDS` give the batch up to the caller,
                    // which retries the update later: a worker that answers
                    // every batch with an error (another class setup, say)
                    // is not flooded.
                    if attempt % workers.len() == 0 {
                        failed_rounds += 1;
                        if failed_rounds >= MAX_FAILED_ROUNDS {
                            self.health.incr("shards_failed");
                            return Err(RuntimeError::Zenoh(format!(
                                "no {family} worker answered shard {} in {attempt} attempts; last: {e}",
                                batch.batch
                            )));
                        }
                        tokio::time::sleep(Duration::from_millis(50 << failed_rounds)).await;
                    }
                    self.health.incr("shards_resent");
                    tracing::warn!(%family, %worker, "re-sending shard {}: {e}", batch.batch);
                }
            }
        }
    }

    async fn ask(
        &self,
        batch: &toponet_proto::PartBatch,
        worker: &Name,
        payload: Vec<u8>,
    ) -> Result<toponet_proto::PartResults, String> {
        let key = keys::eval(&batch.template, worker);
        let replies = self
            .session
            .get(key)
            .payload(payload)
            .encoding(Encoding::APPLICATION_OCTET_STREAM)
            .consolidation(ConsolidationMode::None)
            .congestion_control(CongestionControl::Block)
            .timeout(self.timeout)
            .await
            .map_err(|e| e.to_string())?;
        let mut last = "no reply (timeout)".to_string();
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(s) => match read_binary::<toponet_proto::PartResults>(s.payload()) {
                    Ok(r) => match r.check_answers(batch) {
                        Ok(()) => return Ok(r),
                        Err(e) => {
                            self.health
                                .reject("results_mismatch", format!("from {worker}: {e}"));
                            last = e;
                        }
                    },
                    Err(e) => {
                        self.health.reject("results_decode", &e);
                        last = e.to_string();
                    }
                },
                Err(e) => {
                    last = format!(
                        "error reply: {}",
                        String::from_utf8_lossy(&e.payload().to_bytes())
                    );
                    self.health
                        .reject("results_error", format!("from {worker}: {last}"));
                }
            }
        }
        Err(last)
    }
}

/// Awaits all futures concurrently, results in order.
async fn join_all<F: std::future::Future>(futures: Vec<F>) -> Vec<F::Output> {
    let mut futures: Vec<_> = futures.into_iter().map(Box::pin).collect();
    let mut out: Vec<Option<F::Output>> = (0..futures.len()).map(|_| None).collect();
    std::future::poll_fn(|cx| {
        let mut pending = false;
        for (f, o) in futures.iter_mut().zip(out.iter_mut()) {
            if o.is_none() {
                match f.as_mut().poll(cx) {
                    std::task::Poll::Ready(v) => *o = Some(v),
                    std::task::Poll::Pending => pending = true,
                }
            }
        }
        if pending {
            std::task::Poll::Pending
        } else {
            std::task::Poll::Ready(())
        }
    })
    .await;
    out.into_iter()
        .map(|o| o.expect("every future finished"))
        .collect()
}

/// Waits for the next change of the live workers.
async fn wait_for_change(rx: &mut tokio::sync::watch::Receiver<u64>) -> Result<(), RuntimeError> {
    rx.changed()
        .await
        .map_err(|_| RuntimeError::Zenoh("worker liveliness ended".into()))
}
