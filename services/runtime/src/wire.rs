//! Proto messages on Zenoh: one place that turns messages into payloads
//! with the right encoding and congestion control, and samples back into
//! messages; and waiting for the other side before the first put.

use std::future::Future;

use toponet_proto::{Internal, Public, decode, decode_json, encode, encode_json};
use zenoh::bytes::Encoding;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;

use crate::RuntimeError;

/// Puts a public message as JSON (`application/json`).
pub async fn put_json<M: Public>(
    session: &zenoh::Session,
    key: &str,
    message: &M,
    congestion: CongestionControl,
) -> Result<(), RuntimeError> {
    session
        .put(key, encode_json(message))
        .encoding(Encoding::APPLICATION_JSON)
        .congestion_control(congestion)
        .await
        .map_err(RuntimeError::zenoh)
}

/// Puts an internal message as a binary frame.
pub async fn put_binary<M: Internal>(
    session: &zenoh::Session,
    key: &str,
    message: &M,
    congestion: CongestionControl,
) -> Result<(), RuntimeError> {
    session
        .put(key, encode(message))
        .encoding(Encoding::APPLICATION_OCTET_STREAM)
        .congestion_control(congestion)
        .await
        .map_err(RuntimeError::zenoh)
}

/// Reads a public message from a payload.
pub fn read_json<M: Public>(
    payload: &zenoh::bytes::ZBytes,
) -> Result<M, toponet_proto::DecodeError> {
    decode_json(&payload.to_bytes())
}

/// Reads an internal message from a payload.
pub fn read_binary<M: Internal>(
    payload: &zenoh::bytes::ZBytes,
) -> Result<M, toponet_proto::DecodeError> {
    decode(&payload.to_bytes())
}

/// Waits until `publisher` has a matching subscriber (or `cancel` fires:
/// then `false`). Declarations take time to travel; a put sent before they
/// arrive is lost (DESIGN.md section 7).
pub async fn wait_for_subscribers<'a>(
    publisher: &Publisher<'a>,
    cancel: impl Future<Output = ()>,
) -> Result<bool, RuntimeError> {
    let listener = publisher
        .matching_listener()
        .await
        .map_err(RuntimeError::zenoh)?;
    let now = publisher
        .matching_status()
        .await
        .map_err(RuntimeError::zenoh)?;
    until_matching(now.matching(), || listener.recv_async(), cancel).await
}

/// Waits until a queryable matching `key` exists (or `cancel` fires: then `false`).
pub async fn wait_for_queryable(
    session: &zenoh::Session,
    key: &str,
    cancel: impl Future<Output = ()>,
) -> Result<bool, RuntimeError> {
    let querier = session
        .declare_querier(key.to_string())
        .await
        .map_err(RuntimeError::zenoh)?;
    let listener = querier
        .matching_listener()
        .await
        .map_err(RuntimeError::zenoh)?;
    let now = querier
        .matching_status()
        .await
        .map_err(RuntimeError::zenoh)?;
    until_matching(now.matching(), || listener.recv_async(), cancel).await
}

/// The wait both of the above share: `true` as soon as a matching status
/// arrives (or `already` is), `false` if `cancel` fires first.
async fn until_matching<F, Fut, E>(
    already: bool,
    mut next: F,
    cancel: impl Future<Output = ()>,
) -> Result<bool, RuntimeError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<zenoh::matching::MatchingStatus, E>>,
    E: std::fmt::Display,
{
    if already {
        return Ok(true);
    }
    tokio::pin!(cancel);
    loop {
        tokio::select! {
            status = next() => match status {
                Ok(s) if s.matching() => return Ok(true),
                Ok(_) => {}
                Err(e) => return Err(RuntimeError::zenoh(e)),
            },
            () = &mut cancel => return Ok(false),
        }
    }
}

/// Reads the topo-mapper's graph snapshot (`toponet/<robot>/graph/snapshot`):
/// how a service that missed a delta catches up.
pub async fn fetch_snapshot(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
) -> Result<toponet_proto::GraphSnapshot, String> {
    let replies = session
        .get(toponet_proto::keys::graph_snapshot(robot))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(std::time::Duration::from_secs(5))
        .await
        .map_err(crate::zenoh_message)?;
    // Any session can answer on the key: a reply that does not decode (a
    // mapper of another version, junk) does not hide the real mapper's.
    let mut last = "no snapshot".to_string();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            match read_binary::<toponet_proto::GraphSnapshot>(s.payload()) {
                Ok(snapshot) => return Ok(snapshot),
                Err(e) => last = e.to_string(),
            }
        }
    }
    Err(last)
}

/// At most this many replies to one history or likelihood fetch are read,
/// and at most [`MAX_FETCH_BYTES`] of their payloads: what a fetch holds
/// is bounded whoever answers (a graph of 65,536 places, about 10 KB
/// each, is far past a building's).
pub const MAX_FETCH_REPLIES: usize = 1 << 16;
/// See [`MAX_FETCH_REPLIES`].
pub const MAX_FETCH_BYTES: usize = 1 << 30;

/// How often a consumer of the topo-mapper's deltas may fetch its
/// snapshot on a delta's word: a token bucket of [`SnapshotBudget::BURST`]
/// fetches, refilled at [`SnapshotBudget::PER_SECOND`].
///
/// A snapshot is the whole graph (about 10 KB a place with the default
/// views, 1.8 MB at 170 places), and a delta that asks for one (numbered
/// ahead, or of another graph) can be 20 bytes from anyone on the key. So
/// the aggregator and the place-worker spend a budget on them: a real gap
/// or a new graph fits it (a few fetches, then one a second), a flood of
/// such deltas costs the mapper one snapshot a second per consumer however
/// fast it comes. A delta that finds the budget spent is counted
/// (`snapshot_deferred`) and leaves a resync owed, which the consumer runs
/// once the budget allows ([`SnapshotBudget::ready_at`]): whatever the
/// deferred deltas meant (a gap, a new graph, nothing), the snapshot then
/// says it.
#[derive(Clone, Debug)]
pub struct SnapshotBudget {
    /// Saved-up time, in nanoseconds: a fetch costs a second's worth.
    credit_ns: u128,
    at: std::time::Instant,
    /// A delta wanted a fetch the budget did not have.
    owed: bool,
    /// Resyncs failed in a row, and no resync before this.
    failures: u32,
    not_before: std::time::Instant,
}

impl SnapshotBudget {
    /// Fetches allowed at once.
    pub const BURST: u32 = 4;
    /// Fetches allowed per second after the burst.
    pub const PER_SECOND: u32 = 1;

    const COST_NS: u128 = 1_000_000_000 / Self::PER_SECOND as u128;
    const FULL_NS: u128 = Self::BURST as u128 * Self::COST_NS;

    /// A full budget as of `now`.
    pub fn new(now: std::time::Instant) -> Self {
        SnapshotBudget {
            credit_ns: Self::FULL_NS,
            at: now,
            owed: false,
            failures: 0,
            not_before: now,
        }
    }

    fn refill(&mut self, now: std::time::Instant) {
        let dt = now.saturating_duration_since(self.at).as_nanos();
        self.credit_ns = (self.credit_ns + dt).min(Self::FULL_NS);
        self.at = self.at.max(now);
    }

    /// Spends one fetch at `now`, if the budget has one.
    pub fn take(&mut self, now: std::time::Instant) -> bool {
        self.refill(now);
        if self.credit_ns >= Self::COST_NS {
            self.credit_ns -= Self::COST_NS;
            true
        } else {
            false
        }
    }

    /// When the next fetch is allowed (`now` or later).
    pub fn ready_at(&self, now: std::time::Instant) -> std::time::Instant {
        let mut b = self.clone();
        b.refill(now);
        let short = Self::COST_NS.saturating_sub(b.credit_ns);
        now + std::time::Duration::from_nanos(short as u64)
    }

    /// Spends a fetch now for `delta`, which wants the mapper's snapshot;
    /// without one left, or while a resync is owed, defers it
    /// ([`SnapshotBudget::defers`]).
    pub fn allow(&mut self, health: &crate::Health, delta: &toponet_proto::GraphDelta) -> bool {
        if self.defers(health, delta) {
            return false;
        }
        if self.take(std::time::Instant::now()) {
            return true;
        }
        self.owed = true;
        self.count_deferred(health, delta);
        false
    }

    /// Whether a resync is owed, which settles `delta` too (and gets the
    /// next fetch): then the delta is counted as `snapshot_deferred` and
    /// the caller does no work for it, no fetch and no history query.
    pub fn defers(&self, health: &crate::Health, delta: &toponet_proto::GraphDelta) -> bool {
        if self.owed {
            self.count_deferred(health, delta);
        }
        self.owed
    }

    fn count_deferred(&self, health: &crate::Health, delta: &toponet_proto::GraphDelta) {
        health.incr("snapshot_deferred");
        tracing::debug!(
            "delta {} of graph {:016x} wants a snapshot: deferred to the resync owed",
            delta.seq,
            delta.graph_epoch
        );
    }

    /// Longest wait between resyncs that keep failing.
    pub const MAX_BACKOFF: std::time::Duration = std::time::Duration::from_secs(30);

    /// The resync begun got its snapshot: the next failure waits 1 s again.
    pub fn resync_done(&mut self) {
        self.failures = 0;
    }

    /// Owes a resync: something the mapper sent was lost (a delta dropped
    /// by a full inbox).
    pub fn owe(&mut self) {
        self.owed = true;
    }

    /// The topo-mapper came (back) up ([`crate::watch::MapperWatch`]): a
    /// resync is owed, due as soon as the budget has a fetch, whatever the
    /// backoff of the resyncs that failed while it was down.
    pub fn mapper_up(&mut self) {
        self.owed = true;
        self.failures = 0;
        self.not_before = std::time::Instant::now();
    }

    /// The resync begun failed (no snapshot came): another is owed, after
    /// 1, 2, 4, ... seconds as failures go on, at most
    /// [`SnapshotBudget::MAX_BACKOFF`], so a mapper that is down costs a
    /// waiting fetch now and then, not every second.
    pub fn resync_failed(&mut self) {
        self.owed = true;
        let wait = std::time::Duration::from_secs(1u64 << self.failures.min(5));
        self.failures = self.failures.saturating_add(1);
        self.not_before = std::time::Instant::now() + wait.min(Self::MAX_BACKOFF);
    }

    /// When the resync owed is due, if one is.
    pub fn resync_due(&self) -> Option<tokio::time::Instant> {
        let at = self
            .ready_at(std::time::Instant::now())
            .max(self.not_before);
        self.owed.then(|| tokio::time::Instant::from_std(at))
    }

    /// Begins the resync owed, spending a fetch (counted as `resyncs`):
    /// `false` if none is owed or it is not due yet. A resync that then
    /// fails says so ([`SnapshotBudget::resync_failed`]); one that got its
    /// snapshot, [`SnapshotBudget::resync_done`].
    pub fn begin_resync(&mut self, health: &crate::Health) -> bool {
        let now = std::time::Instant::now();
        if !self.owed || now < self.not_before || !self.take(now) {
            return false;
        }
        self.owed = false;
        health.incr("resyncs");
        true
    }
}

/// What a delta of another graph than `followed` means, from the
/// topo-mapper's snapshot: `Some(snapshot)` where the mapper began a new
/// graph (the consumer starts over from it); else a late delta of an old
/// graph, or the snapshot failed: the delta is counted
/// (`deltas_other_graph`), logged, and `None`.
pub async fn new_graph_of(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
    health: &crate::Health,
    followed: u64,
    delta: &toponet_proto::GraphDelta,
) -> Option<toponet_proto::GraphSnapshot> {
    use toponet_proto::{Follow, follow};
    match fetch_snapshot(session, robot).await {
        Ok(s) if follow(followed, s.graph_epoch) == Follow::Other => return Some(s),
        Ok(s) => tracing::warn!(
            "dropped delta {} of graph {:016x}: the mapper's graph is {:016x}, the one followed",
            delta.seq,
            delta.graph_epoch,
            s.graph_epoch
        ),
        Err(e) => tracing::warn!(
            "dropped delta {} of graph {:016x} (following {followed:016x}): the mapper's \
             snapshot, which says whether it began a new graph, failed: {e}",
            delta.seq,
            delta.graph_epoch
        ),
    }
    health.incr("deltas_other_graph");
    None
}

/// Reads the topo-mapper's deltas numbered `from` and later
/// (`toponet/<robot>/graph/history`), in order. `Ok` only when they are
/// consecutive from `from` on; empty when the mapper has no newer ones or
/// nobody answers; `Err` when an error reply comes or the answer has holes
/// (a reply that does not decode is passed over, and named if it made one).
pub async fn fetch_history(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
    from: u64,
) -> Result<Vec<toponet_proto::GraphDelta>, String> {
    let replies = session
        .get(format!(
            "{}?from={from}",
            toponet_proto::keys::graph_history(robot)
        ))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(std::time::Duration::from_secs(5))
        .await
        .map_err(crate::zenoh_message)?;
    let mut out = Vec::new();
    let mut bytes = 0usize;
    // A reply that does not decode (anyone can answer on the key) is
    // passed over; if the mapper's own answer then has holes, the error
    // says why.
    let mut undecodable: Option<String> = None;
    while let Ok(r) = replies.recv_async().await {
        match r.result() {
            Ok(s) => {
                bytes = bytes.saturating_add(s.payload().len());
                if out.len() == MAX_FETCH_REPLIES || bytes > MAX_FETCH_BYTES {
                    return Err(format!(
                        "history from {from}: over {MAX_FETCH_REPLIES} replies or \
                         {MAX_FETCH_BYTES} bytes"
                    ));
                }
                match read_binary::<toponet_proto::GraphDelta>(s.payload()) {
                    Ok(d) => out.push(d),
                    Err(e) => undecodable = Some(e.to_string()),
                }
            }
            Err(e) => {
                return Err(format!(
                    "history refused: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                ));
            }
        }
    }
    out.sort_by_key(|d| d.seq);
    out.dedup_by_key(|d| d.seq);
    if out
        .iter()
        .enumerate()
        .any(|(k, d)| from.checked_add(k as u64) != Some(d.seq))
    {
        return Err(match undecodable {
            Some(e) => format!("history from {from} has holes (a reply did not decode: {e})"),
            None => format!("history from {from} has holes"),
        });
    }
    Ok(out)
}

/// Every place's likelihoods as the place-worker serves them
/// (`toponet/<robot>/likelihood/**`), as the samples arrived (key and
/// payload), for the receiver to decode, check and count like a live
/// sample; empty if nobody answers in 5 s. Error replies are skipped, and
/// replies past [`MAX_FETCH_REPLIES`] or [`MAX_FETCH_BYTES`] (logged).
pub async fn fetch_likelihood_samples(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
) -> Vec<zenoh::sample::Sample> {
    let Ok(replies) = session
        .get(toponet_proto::keys::likelihood_all(robot))
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(std::time::Duration::from_secs(5))
        .await
    else {
        return Vec::new();
    };
    let mut out = Vec::new();
    let (mut bytes, mut skipped) = (0usize, 0usize);
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.into_result() {
            bytes = bytes.saturating_add(s.payload().len());
            if out.len() == MAX_FETCH_REPLIES || bytes > MAX_FETCH_BYTES {
                skipped += 1;
            } else {
                out.push(s);
            }
        }
    }
    if skipped > 0 {
        tracing::warn!(
            kept = out.len(),
            skipped,
            "likelihood fetch: replies past {MAX_FETCH_REPLIES} or {MAX_FETCH_BYTES} bytes skipped"
        );
    }
    out
}

/// Every place's likelihoods the place-worker serves, decoded; replies that
/// do not decode are skipped (a service checks and counts them through
/// [`fetch_likelihood_samples`] instead).
pub async fn fetch_likelihoods(
    session: &zenoh::Session,
    robot: &toponet_proto::Name,
) -> Vec<toponet_proto::PlaceLikelihoods> {
    fetch_likelihood_samples(session, robot)
        .await
        .iter()
        .filter_map(|s| read_binary::<toponet_proto::PlaceLikelihoods>(s.payload()).ok())
        .collect()
}

/// A future that resolves once `rx` sees `true` (or its sender is gone):
/// the shutdown signal services pass to their tasks.
pub async fn shutdown_of(mut rx: tokio::sync::watch::Receiver<bool>) {
    while !*rx.borrow_and_update() {
        if rx.changed().await.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::SnapshotBudget;

    /// A burst of fetches, then one a second, however often they are asked.
    #[test]
    fn the_snapshot_budget_allows_a_burst_then_one_a_second() {
        let t0 = Instant::now();
        let mut b = SnapshotBudget::new(t0);
        let burst = SnapshotBudget::BURST as usize;
        for k in 0..burst {
            assert!(b.take(t0), "fetch {k} of the burst");
        }
        assert!(!b.take(t0));
        assert_eq!(b.ready_at(t0), t0 + Duration::from_secs(1));
        // A flood over 10 s (1000 asks) gets 10 fetches.
        let granted = (1..=1000)
            .filter(|&k| b.take(t0 + Duration::from_millis(10 * k)))
            .count();
        assert_eq!(granted, 10);
        // Idle long enough, it is full again, no more than full.
        let later = t0 + Duration::from_secs(3600);
        assert_eq!(b.ready_at(later), later);
        assert_eq!((0..10).filter(|_| b.take(later)).count(), burst);
        // Instants before the last one asked (another clock) spend nothing new.
        assert!(!b.take(t0));
    }

    /// A reply on the snapshot key that does not decode, first to arrive,
    /// does not hide the mapper's; with only junk the error says why.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_junk_snapshot_reply_does_not_hide_the_real_one() {
        let session = crate::open_session(&crate::SessionConfig::default())
            .await
            .unwrap();
        let robot = toponet_proto::Name::new("r1").unwrap();
        let key = toponet_proto::keys::graph_snapshot(&robot);
        let junk = session
            .declare_queryable(key.clone())
            .callback({
                let key = key.clone();
                move |q| {
                    let key = key.clone();
                    tokio::spawn(async move { q.reply(key, vec![0xff; 7]).await.unwrap() });
                }
            })
            .await
            .unwrap();
        let fetched = super::fetch_snapshot(&session, &robot).await;
        assert!(
            fetched.as_ref().is_err_and(|e| e != "no snapshot"),
            "{fetched:?}"
        );
        let real = toponet_proto::GraphSnapshot::new(0x5eed, 3, 1.5, Vec::new(), Vec::new());
        let bytes = toponet_proto::encode(&real);
        let _mapper = session
            .declare_queryable(key.clone())
            .callback({
                let key = key.clone();
                move |q| {
                    let (key, bytes) = (key.clone(), bytes.clone());
                    tokio::spawn(async move {
                        // After the junk.
                        tokio::time::sleep(Duration::from_millis(200)).await;
                        q.reply(key, bytes).await.unwrap()
                    });
                }
            })
            .await
            .unwrap();
        let fetched = super::fetch_snapshot(&session, &robot).await.unwrap();
        assert_eq!(
            toponet_proto::encode(&fetched),
            toponet_proto::encode(&real)
        );
        junk.undeclare().await.unwrap();
        session.close().await.unwrap();
    }

    /// Resyncs that keep failing wait longer each time, up to the cap;
    /// one that succeeds starts the waits over.
    #[test]
    fn failing_resyncs_back_off() {
        let health = crate::Health::new("test", "t");
        let mut b = SnapshotBudget::new(Instant::now());
        assert_eq!(b.resync_due(), None);
        b.owe();
        assert!(b.begin_resync(&health));
        let mut waits = Vec::new();
        for _ in 0..8 {
            b.resync_failed();
            let now = tokio::time::Instant::now();
            let due = b.resync_due().expect("owed");
            waits.push((due - now).as_secs_f64().round() as u64);
            // Not before it is due.
            assert!(!b.begin_resync(&health));
            b.not_before = Instant::now();
            b.credit_ns = SnapshotBudget::FULL_NS;
            assert!(b.begin_resync(&health));
        }
        assert_eq!(waits, [1, 2, 4, 8, 16, 30, 30, 30]);
        b.resync_done();
        b.resync_failed();
        let due = b.resync_due().unwrap() - tokio::time::Instant::now();
        assert_eq!(due.as_secs_f64().round() as u64, 1);
        assert_eq!(health.counter("resyncs"), 9);
    }

    #[test]
    fn a_mapper_back_up_ends_the_backoff() {
        let health = crate::Health::new("test", "t");
        let mut b = SnapshotBudget::new(Instant::now());
        // Up with nothing owed: a resync is owed, due now.
        b.mapper_up();
        assert!(b.begin_resync(&health));
        for _ in 0..6 {
            b.resync_failed();
            b.not_before = Instant::now();
            b.credit_ns = SnapshotBudget::FULL_NS;
            assert!(b.begin_resync(&health));
        }
        b.resync_failed();
        let due = b.resync_due().unwrap() - tokio::time::Instant::now();
        assert!(due > std::time::Duration::from_secs(29), "{due:?}");
        assert!(!b.begin_resync(&health));
        b.mapper_up();
        assert!(b.resync_due().unwrap() <= tokio::time::Instant::now());
        assert!(b.begin_resync(&health));
        // And the next failure waits 1 s again.
        b.resync_failed();
        let due = b.resync_due().unwrap() - tokio::time::Instant::now();
        assert_eq!(due.as_secs_f64().round() as u64, 1);
        // The budget still bounds it: a mapper flapping up costs at most
        // the burst at once.
        b.not_before = Instant::now();
        let mut begun = 0;
        for _ in 0..20 {
            b.mapper_up();
            begun += u32::from(b.begin_resync(&health));
        }
        assert!(begun <= SnapshotBudget::BURST, "{begun}");
    }
}
