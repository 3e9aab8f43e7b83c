//! Subscriptions that never hold Zenoh up.
//!
//! Zenoh's default subscriber handler is a 256-slot channel whose sender
//! blocks when it is full (`zenoh::handlers::FifoChannel`), and the sender
//! is the session's receive path: while one subscriber's channel is full,
//! nothing else the session receives on that link gets through, not the
//! query replies and liveliness tokens the service may be waiting for at
//! that moment. A service busy for a while (an aggregator waiting on its
//! workers, a consumer fetching a snapshot) behind a burst of samples (a
//! flood of junk, a fast robot, a catch-up) then stops hearing the very
//! answers it waits for, and waits out its timeouts one sample at a time.
//!
//! Queryables hand their queries over the same way, and a service that
//! waits on the network (the topo-mapper for a polar reply, the aggregator
//! for a snapshot) blocks its session behind 256 unanswered queries just as
//! well.
//!
//! An [`Inbox`] takes every sample (or query) at once from Zenoh's thread
//! into a queue of its own, bounded by count and by bytes. Past either
//! bound the oldest goes and the service's health counts it (the inbox's
//! `dropped` counter), and [`Inbox::take_dropped`] tells the service, which
//! recovers what a lost sample carried (gaps in the deltas are replayed,
//! missing likelihoods asked again, stale scans and poses are of no use),
//! as it does when the network loses one. A dropped query gets its final
//! reply with no answer, as one that finds nothing does.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use zenoh::query::Query;
use zenoh::sample::Sample;

use crate::{Health, RuntimeError};

/// How much an [`Inbox`] holds before it drops the oldest sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bounds {
    /// Most samples.
    pub samples: usize,
    /// Most payload bytes (over all samples held).
    pub bytes: usize,
}

impl Bounds {
    /// `samples` samples of at most `bytes` payload bytes in all.
    pub const fn new(samples: usize, bytes: usize) -> Self {
        Bounds { samples, bytes }
    }
}

/// What an [`Inbox`] holds: its size against the byte bound.
pub trait Weight {
    /// Bytes it counts as.
    fn weight(&self) -> usize;
}

impl Weight for Sample {
    fn weight(&self) -> usize {
        self.payload().len()
    }
}

impl Weight for Query {
    fn weight(&self) -> usize {
        self.payload().map_or(0, |p| p.len()) + self.parameters().as_str().len()
    }
}

#[derive(Debug)]
struct Queue<T> {
    samples: VecDeque<(T, usize)>,
    bytes: usize,
}

#[derive(Debug)]
struct Shared<T> {
    queue: Mutex<Queue<T>>,
    ready: tokio::sync::Notify,
    /// Dropped since the last [`Inbox::take_dropped`].
    dropped: AtomicU64,
}

/// The declaration an inbox is fed by; undeclared with the inbox.
#[derive(Debug)]
enum Feed {
    Subscriber(#[allow(dead_code)] zenoh::pubsub::Subscriber<()>),
    Queryable(#[allow(dead_code)] zenoh::query::Queryable<()>),
}

/// The receiving end of a subscription ([`Inbox::subscribe`]) or a
/// queryable ([`Inbox::queryable`]); it lives as long as the inbox.
#[derive(Debug)]
pub struct Inbox<T = Sample> {
    shared: Arc<Shared<T>>,
    _feed: Feed,
}

/// A new inbox's queue, and the callback that feeds it (for Zenoh's
/// thread): past `bounds` it drops the oldest, counted in `health` as
/// `dropped`.
fn fed<T: Weight + Send + 'static>(
    bounds: Bounds,
    health: &Health,
    dropped: &'static str,
) -> (Arc<Shared<T>>, impl Fn(T) + Send + Sync + 'static) {
    let shared = Arc::new(Shared {
        queue: Mutex::new(Queue {
            samples: VecDeque::new(),
            bytes: 0,
        }),
        ready: tokio::sync::Notify::new(),
        dropped: AtomicU64::new(0),
    });
    let (s, h) = (Arc::clone(&shared), health.clone());
    (shared, move |item| push(&s, item, bounds, &h, dropped))
}

impl Inbox<Sample> {
    /// Subscribes `session` to `key`; samples past `bounds` drop the
    /// oldest, counted in `health` as `dropped` (a counter name such as
    /// `deltas_dropped`).
    pub async fn subscribe(
        session: &zenoh::Session,
        key: &str,
        bounds: Bounds,
        health: &Health,
        dropped: &'static str,
    ) -> Result<Self, RuntimeError> {
        let (shared, feed) = fed(bounds, health, dropped);
        let subscriber = session
            .declare_subscriber(key.to_string())
            .callback(feed)
            .await
            .map_err(RuntimeError::zenoh)?;
        Ok(Inbox {
            shared,
            _feed: Feed::Subscriber(subscriber),
        })
    }
}

impl Inbox<Query> {
    /// Declares a queryable on `key` whose queries wait here; queries past
    /// `bounds` drop the oldest (answered with nothing), counted in
    /// `health` as `dropped`.
    pub async fn queryable(
        session: &zenoh::Session,
        key: &str,
        bounds: Bounds,
        health: &Health,
        dropped: &'static str,
    ) -> Result<Self, RuntimeError> {
        let (shared, feed) = fed(bounds, health, dropped);
        let queryable = session
            .declare_queryable(key.to_string())
            .callback(feed)
            .await
            .map_err(RuntimeError::zenoh)?;
        Ok(Inbox {
            shared,
            _feed: Feed::Queryable(queryable),
        })
    }
}

impl<T> Inbox<T> {
    /// The oldest sample, waiting for one if there is none.
    pub async fn recv(&self) -> T {
        loop {
            if let Some(s) = self.try_recv() {
                return s;
            }
            // A sample pushed between the check and here leaves a permit:
            // this returns at once then.
            self.shared.ready.notified().await;
        }
    }

    /// The oldest sample, if there is one.
    pub fn try_recv(&self) -> Option<T> {
        let mut q = lock(&self.shared);
        let (s, n) = q.samples.pop_front()?;
        q.bytes -= n;
        Some(s)
    }

    /// Samples waiting.
    pub fn len(&self) -> usize {
        lock(&self.shared).samples.len()
    }

    /// Whether no sample waits.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// How many were dropped since the last call: what they carried is
    /// the service's to recover.
    pub fn take_dropped(&self) -> u64 {
        self.shared.dropped.swap(0, Ordering::Relaxed)
    }
}

fn lock<T>(shared: &Shared<T>) -> std::sync::MutexGuard<'_, Queue<T>> {
    // Plain data behind the lock: a panic elsewhere leaves it usable.
    shared.queue.lock().unwrap_or_else(|e| e.into_inner())
}

/// Queues `item`, dropping the oldest past `bounds` (the new one itself
/// if it alone is past the byte bound), and counts the dropped in
/// `health` as `dropped` and in the inbox.
fn push<T: Weight>(shared: &Shared<T>, item: T, bounds: Bounds, health: &Health, dropped: &str) {
    let n = item.weight();
    let mut gone = Vec::new();
    if n > bounds.bytes {
        gone.push(item);
    } else {
        let mut q = lock(shared);
        while !q.samples.is_empty()
            && (q.samples.len() >= bounds.samples.max(1) || q.bytes + n > bounds.bytes)
        {
            let (old, m) = q.samples.pop_front().expect("not empty");
            q.bytes -= m;
            gone.push(old);
        }
        q.samples.push_back((item, n));
        q.bytes += n;
    }
    shared.ready.notify_one();
    if !gone.is_empty() {
        shared
            .dropped
            .fetch_add(gone.len() as u64, Ordering::Relaxed);
        health.add(dropped, gone.len() as u64);
    }
    // Dropped outside the lock: a query's drop sends its final reply.
    drop(gone);
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::SessionConfig;

    /// Samples put faster than the service takes them are all kept up to
    /// the bounds, the oldest dropped and counted past them; nothing waits
    /// on the taker. A real session (no endpoints) carries them.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_inbox_keeps_the_newest_within_its_bounds_and_counts_the_rest() {
        let session = crate::open_session(&SessionConfig::default())
            .await
            .unwrap();
        let health = Health::new("test", "t");
        let inbox = Inbox::subscribe(
            &session,
            "test/inbox",
            Bounds::new(1000, 64 * 1024),
            &health,
            "test_dropped",
        )
        .await
        .unwrap();
        // Ten times the default channel, none taken meanwhile: a blocking
        // handler would hold the put up here.
        for k in 0..2560u32 {
            tokio::time::timeout(
                Duration::from_secs(30),
                session.put("test/inbox", k.to_le_bytes().to_vec()),
            )
            .await
            .expect("the put went through")
            .unwrap();
        }
        assert_eq!(inbox.len(), 1000);
        assert_eq!(health.counter("test_dropped"), 1560);
        assert_eq!(inbox.take_dropped(), 1560);
        assert_eq!(inbox.take_dropped(), 0);
        let first = inbox.recv().await;
        assert_eq!(first.payload().to_bytes().as_ref(), 1560u32.to_le_bytes());
        let mut last = None;
        while let Some(s) = inbox.try_recv() {
            last = Some(s);
        }
        let last = last.unwrap();
        assert_eq!(last.payload().to_bytes().as_ref(), 2559u32.to_le_bytes());
        assert!(inbox.is_empty());
        // The byte bound: 100 samples of 1 KiB in 64 KiB keep the last 64;
        // one sample larger than the bound is dropped itself.
        for k in 0..100u8 {
            session.put("test/inbox", vec![k; 1024]).await.unwrap();
        }
        session
            .put("test/inbox", vec![0u8; 64 * 1024 + 1])
            .await
            .unwrap();
        assert_eq!(inbox.len(), 64);
        assert_eq!(health.counter("test_dropped"), 1560 + 36 + 1);
        assert_eq!(inbox.take_dropped(), 36 + 1);
        assert_eq!(inbox.recv().await.payload().to_bytes()[0], 36);
        session.close().await.unwrap();
    }

    /// Queries past the bound drop the oldest, which is answered with
    /// nothing at once; the kept ones wait for the service's reply.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_query_inbox_answers_the_dropped_with_nothing() {
        let session = crate::open_session(&SessionConfig::default())
            .await
            .unwrap();
        let health = Health::new("test", "t");
        let inbox = Inbox::queryable(
            &session,
            "test/asked",
            Bounds::new(2, 1 << 20),
            &health,
            "asked_dropped",
        )
        .await
        .unwrap();
        let mut replies = Vec::new();
        for k in 0..3 {
            replies.push(
                session
                    .get(format!("test/asked?k={k}"))
                    .timeout(Duration::from_secs(30))
                    .await
                    .unwrap(),
            );
        }
        assert_eq!(inbox.take_dropped(), 1);
        assert_eq!(health.counter("asked_dropped"), 1);
        // The first, dropped: its replies end with none.
        let first = tokio::time::timeout(Duration::from_secs(10), replies[0].recv_async()).await;
        assert!(matches!(first, Ok(Err(_))), "{first:?}");
        while let Some(q) = inbox.try_recv() {
            let k = q.parameters().as_str().to_string();
            q.reply("test/asked", k.into_bytes()).await.unwrap();
        }
        for (k, r) in replies.iter().enumerate().skip(1) {
            let got = r.recv_async().await.unwrap().into_result().unwrap();
            assert_eq!(
                got.payload().to_bytes().as_ref(),
                format!("k={k}").as_bytes()
            );
        }
        session.close().await.unwrap();
    }
}
