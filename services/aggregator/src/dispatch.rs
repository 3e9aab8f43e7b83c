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
use toponet_proto::{Name, ResultsError, keys};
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
                    match s.kind() {
                        SampleKind::Put => {
                            tracing::info!(%template, %worker, "worker joined");
                            live.workers
                                .entry(template.to_string())
                                .or_default()
                                .insert(worker);
                        }
                        SampleKind::Delete => {
                            tracing::info!(%template, %worker, "worker left");
                            h.incr("workers_lost");
                            // A family whose last worker left has no entry:
                            // entries come and go with live tokens only.
                            if let Some(set) = live.workers.get_mut(template.as_str()) {
                                set.remove(&worker);
                                if set.is_empty() {
                                    live.workers.remove(template.as_str());
                                }
                            }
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
            .map_err(toponet_runtime::zenoh_message)?;
        let mut last = "no answer (dropped or timed out)".to_string();
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(s) => match read_binary::<toponet_proto::PartResults>(s.payload()) {
                    Ok(r) => match r.check_answers(batch) {
                        Ok(()) => return Ok(r),
                        Err(e) => {
                            // Values no template SPN gives are told apart
                            // from an answer to another question; either
                            // way the reply is not taken.
                            let reason = match e {
                                ResultsError::Impossible { .. } => "results_impossible",
                                _ => "results_mismatch",
                            };
                            self.health.reject(reason, format!("from {worker}: {e}"));
                            last = e.to_string();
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

#[cfg(test)]
mod tests {
    use std::sync::atomic::AtomicBool;

    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use toponet_model::template::Template;
    use toponet_model::template_spn::{PartOutputs, evaluate_parts};
    use toponet_model::topo::TopoNet;
    use toponet_proto::{
        RESULT_ABS_TOLERANCE, RESULT_EXACT_SPREAD, RESULT_REL_TOLERANCE, ResultsError, encode,
    };
    use toponet_runtime::SessionConfig;
    use toponet_spn::MISSING;

    use super::*;
    use crate::state::tests::{tiny_model, tiny_model_with_prior};

    const C: usize = 6;

    /// `batch` as the dispatcher sends it, numbered `id`.
    fn wire_batch(id: u64, batch: &PartBatch) -> toponet_proto::PartBatch {
        let t = batch.template;
        let mut w = toponet_proto::PartBatch::new(
            id,
            Name::new(t.name()).unwrap(),
            batch.num_classes,
            t.size() as u32,
            batch.log_values.clone(),
        );
        w.clamps = batch.clamps.clone();
        w
    }

    /// What a worker with `model` replies to `wire`: the real template SPN
    /// evaluation (`evaluate_parts`), as the template worker sends it.
    fn evaluate_wire(
        model: &TopoNet,
        wire: &toponet_proto::PartBatch,
    ) -> toponet_proto::PartResults {
        let t = Template::from_name(wire.template.as_str()).unwrap();
        let r = evaluate_parts(
            model.spn(t).unwrap(),
            &PartBatch {
                template: t,
                num_classes: wire.classes,
                log_values: wire.log_values.clone(),
                clamps: wire.clamps.clone(),
                outputs: PartOutputs::ALL,
            },
        )
        .unwrap();
        toponet_proto::PartResults::new(
            wire.batch,
            wire.classes,
            wire.nodes_per_part,
            r.log_value,
            r.log_clamped,
            r.mpe_log_value,
            r.mpe_assignment,
        )
    }

    /// One slot's place values, from one of the kinds a map holds and the
    /// extremes the wire allows: a placeholder's zeros, soft values, a
    /// sharp place (the others hundreds to thousands of nats below: past
    /// the engine's range), classes of probability 0, and magnitudes near
    /// `MAX_LOG_MAGNITUDE`.
    fn slot_values(rng: &mut ChaCha8Rng) -> Vec<f64> {
        let top = rng.random_range(0..C);
        match rng.random_range(0..6) {
            0 => vec![0.0; C],
            1 => (0..C).map(|_| rng.random_range(-9.0..-0.5)).collect(),
            2 => {
                let base = rng.random_range(-50.0..0.0);
                (0..C)
                    .map(|k| {
                        if k == top {
                            base
                        } else {
                            base - rng.random_range(100.0..3000.0)
                        }
                    })
                    .collect()
            }
            3 => (0..C)
                .map(|k| {
                    if k != top && rng.random_bool(0.5) {
                        f64::NEG_INFINITY
                    } else {
                        rng.random_range(-20.0..0.0)
                    }
                })
                .collect(),
            4 => {
                let base = rng.random_range(-9.9e8..9.9e8);
                (0..C)
                    .map(|_| base + rng.random_range(-40.0..0.0))
                    .collect()
            }
            _ => (0..C).map(|_| rng.random_range(-150.0..0.0)).collect(),
        }
    }

    /// A batch of `parts` random parts of `t`, every slot clamped to a
    /// random class with probability `clamp`.
    fn random_batch(rng: &mut ChaCha8Rng, t: Template, parts: usize, clamp: f64) -> PartBatch {
        let n = t.size();
        let mut b = PartBatch {
            template: t,
            num_classes: C as u32,
            log_values: Vec::new(),
            clamps: Vec::new(),
            outputs: PartOutputs::ALL,
        };
        for _ in 0..parts * n {
            b.log_values.extend(slot_values(rng));
            if clamp > 0.0 {
                b.clamps.push(if rng.random_bool(clamp) {
                    rng.random_range(0..C as u32)
                } else {
                    MISSING
                });
            }
        }
        b
    }

    /// Whether part `p` of `b` is within the spread where `check_answers`
    /// bounds `log S` from below (no clamp, every value finite, and the sum
    /// over the slots of each one's largest minus its smallest value at
    /// most `RESULT_EXACT_SPREAD`), and the tolerance of its bounds.
    fn exact_and_tolerance(b: &toponet_proto::PartBatch, p: usize) -> (bool, f64) {
        let n = b.nodes_per_part as usize;
        let unclamped = b.clamps.iter().skip(p * n).take(n).all(|&y| y == MISSING);
        let (mut hi, mut lo, mut mag) = (0.0, 0.0, 0.0);
        for row in b.log_values[p * n * C..(p + 1) * n * C].chunks(C) {
            hi += row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            lo += row.iter().copied().fold(f64::INFINITY, f64::min);
            mag += row
                .iter()
                .filter(|x| x.is_finite())
                .fold(0.0, |m: f64, x| m.max(x.abs()));
        }
        (
            unclamped && lo.is_finite() && hi - lo <= RESULT_EXACT_SPREAD,
            RESULT_ABS_TOLERANCE + RESULT_REL_TOLERANCE * mag,
        )
    }

    /// The check is sound: every answer of a real template SPN passes it,
    /// over every template, with and without clamps, for place values of
    /// every kind, and for a model with weights of 0 (EM without
    /// smoothing), whose parts of probability 0 it must take.
    #[test]
    fn results_of_real_template_spns_pass_the_check() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        for prior in [0.5, 0.0] {
            let model = tiny_model_with_prior(C, 3, prior);
            let (mut checked, mut exact, mut zero) = (0, 0, 0);
            // How close the clamped rows of exact parts come to log S,
            // against the tolerance (the margin the bounds leave).
            let mut worst = 0.0f64;
            for &t in model.templates() {
                for round in 0..6 {
                    let clamp = if round % 2 == 0 { 0.0 } else { 0.3 };
                    let b = wire_batch(round, &random_batch(&mut rng, t, 60, clamp));
                    let r = evaluate_wire(&model, &b);
                    let n = t.size();
                    if let Err(e) = r.check_answers(&b) {
                        // The part's values and answers, to see the bound broken.
                        let p = match e {
                            ResultsError::Impossible { part, .. } => part,
                            _ => 0,
                        };
                        panic!(
                            "prior {prior}, {t}: a real answer refused: {e}\nvalues {:?}\nclamps {:?}\nlog S {}, clamped {:?}",
                            &b.log_values[p * n * C..(p + 1) * n * C],
                            b.clamps.get(p * n..(p + 1) * n),
                            r.log_value[p],
                            &r.log_clamped[p * n * C..(p + 1) * n * C],
                        );
                    }
                    for p in 0..b.len() {
                        checked += 1;
                        zero += usize::from(r.log_value[p] == f64::NEG_INFINITY);
                        let (is_exact, tol) = exact_and_tolerance(&b, p);
                        if !is_exact {
                            continue;
                        }
                        exact += 1;
                        for s in 0..n {
                            let row = &r.log_clamped[(p * n + s) * C..(p * n + s + 1) * C];
                            let m = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                            let z = m + row.iter().map(|x| (x - m).exp()).sum::<f64>().ln();
                            worst = worst.max((z - r.log_value[p]).abs() / tol);
                        }
                    }
                }
            }
            eprintln!(
                "prior {prior}: {checked} parts, {exact} within the spread, {zero} of probability 0; clamped rows within {worst:.2e} of the tolerance"
            );
            assert!(
                exact > 100 && checked - exact > 100,
                "both regimes are exercised"
            );
            assert!(
                worst < 0.01,
                "the tolerance leaves a margin of 100: {worst}"
            );
            if prior == 0.0 {
                assert!(zero > 0, "parts of probability 0 are exercised");
            }
        }
    }

    /// Real results made impossible, each the way a broken or hostile
    /// worker could, are refused as `Impossible`, not as a mismatch.
    #[test]
    fn real_results_made_impossible_are_refused() {
        let model = tiny_model(C, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Soft values only: every part within the spread.
        let mut b = random_batch(&mut rng, Template::Three, 20, 0.0);
        b.log_values = (0..b.log_values.len())
            .map(|_| rng.random_range(-9.0..-0.5))
            .collect();
        let b = wire_batch(7, &b);
        let real = evaluate_wire(&model, &b);
        assert_eq!(real.check_answers(&b), Ok(()));
        // Part 1's first slot starts at 3 * C: its class 2, clamped.
        type Tamper = fn(&mut toponet_proto::PartResults);
        let cases: [(&str, Tamper); 7] = [
            ("NaN clamped", |r| r.log_clamped[5] = f64::NAN),
            ("+inf log S", |r| r.log_value[3] = f64::INFINITY),
            ("+inf MPE", |r| r.mpe_log_value[0] = f64::INFINITY),
            ("huge log S", |r| r.log_value[2] = 1e308),
            ("clamped above the total", |r| {
                r.log_clamped[3 * C + 2] = r.log_value[1] + 0.01;
            }),
            ("every part of probability 0", |r| {
                r.log_value.fill(f64::NEG_INFINITY);
                r.log_clamped.fill(f64::NEG_INFINITY);
                r.mpe_log_value.fill(f64::NEG_INFINITY);
            }),
            ("MPE above log S", |r| {
                r.mpe_log_value[4] = r.log_value[4] + 0.01;
            }),
        ];
        for (what, tamper) in cases {
            let mut r = real.clone();
            tamper(&mut r);
            match r.check_answers(&b) {
                Err(ResultsError::Impossible { batch: 7, .. }) => {}
                other => panic!("{what}: {other:?}"),
            }
        }
    }

    /// A worker whose replies no template SPN gives is counted as
    /// `results_impossible`, re-asked like any bad reply, and given up;
    /// the same worker's real answers are taken. A real Zenoh session
    /// (no endpoints) carries the queries to the worker's queryable.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn impossible_results_are_counted_and_not_taken() {
        let session = toponet_runtime::open_session(&SessionConfig::default())
            .await
            .unwrap();
        let model = Arc::new(tiny_model(C, 3));
        let family = Name::new(Template::Pair.name()).unwrap();
        let worker = Name::new("w0").unwrap();
        let queryable = session
            .declare_queryable(keys::eval(&family, &worker))
            .await
            .unwrap();
        let _token = session
            .liveliness()
            .declare_token(keys::worker_token(&family, &worker))
            .await
            .unwrap();
        let tamper = Arc::new(AtomicBool::new(false));
        let (m, t) = (Arc::clone(&model), Arc::clone(&tamper));
        let key = keys::eval(&family, &worker);
        let serve = tokio::spawn(async move {
            while let Ok(q) = queryable.recv_async().await {
                let b: toponet_proto::PartBatch = read_binary(q.payload().unwrap()).unwrap();
                let mut r = evaluate_wire(&m, &b);
                if t.load(Ordering::Relaxed) {
                    // The right shape, and a value far above what the
                    // place values allow.
                    r.log_value[0] = 1e300;
                }
                q.reply(key.clone(), encode(&r)).await.unwrap();
            }
        });
        let health = Health::new("aggregator", "test");
        let dispatcher =
            Dispatcher::start(session.clone(), health.clone(), Duration::from_secs(5), 64)
                .await
                .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let batch = random_batch(&mut rng, Template::Pair, 10, 0.0);
        let within = |f| tokio::time::timeout(Duration::from_secs(30), f);
        let answer = within(dispatcher.evaluate(&batch)).await.unwrap().unwrap();
        let local = evaluate_parts(model.spn(Template::Pair).unwrap(), &batch).unwrap();
        assert_eq!(answer, local, "real answers are taken");
        assert!(health.report().rejected.is_empty());
        tamper.store(true, Ordering::Relaxed);
        let e = within(dispatcher.evaluate(&batch))
            .await
            .unwrap()
            .unwrap_err();
        assert!(e.to_string().contains("1e300"), "{e}");
        let report = health.report();
        assert_eq!(
            report.rejected,
            BTreeMap::from([(
                "results_impossible".to_string(),
                u64::from(MAX_FAILED_ROUNDS)
            )]),
            "one per attempt, nothing else"
        );
        assert_eq!(health.counter("shards_failed"), 1);
        drop(dispatcher);
        serve.abort();
        session.close().await.unwrap();
    }
}
