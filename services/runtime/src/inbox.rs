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
//! An [`Inbox`] takes every sample at once from Zenoh's thread into a
//! queue of its own, bounded by count and by bytes. Past either bound the
//! oldest sample goes and the service's health counts it (the inbox's
//! `dropped` counter): the services recover what a lost sample carried
//! (gaps in the deltas are replayed, missing likelihoods asked again,
//! stale scans and poses are of no use), as they do when the network
//! loses one.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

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

#[derive(Debug, Default)]
struct Queue {
    samples: VecDeque<(Sample, usize)>,
    bytes: usize,
}

#[derive(Debug)]
struct Shared {
    queue: Mutex<Queue>,
    ready: tokio::sync::Notify,
}

/// The receiving end of a subscription declared by [`Inbox::subscribe`];
/// the subscription lives as long as the inbox.
#[derive(Debug)]
pub struct Inbox {
    shared: Arc<Shared>,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl Inbox {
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
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue::default()),
            ready: tokio::sync::Notify::new(),
        });
        let s = Arc::clone(&shared);
        let h = health.clone();
        let subscriber = session
            .declare_subscriber(key.to_string())
            .callback(move |sample| {
                let lost = push(&s, sample, bounds);
                if lost > 0 {
                    h.add(dropped, lost);
                }
            })
            .await
            .map_err(RuntimeError::zenoh)?;
        Ok(Inbox {
            shared,
            _subscriber: subscriber,
        })
    }

    /// The oldest sample, waiting for one if there is none.
    pub async fn recv(&self) -> Sample {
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
    pub fn try_recv(&self) -> Option<Sample> {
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
}

fn lock(shared: &Shared) -> std::sync::MutexGuard<'_, Queue> {
    // Plain data behind the lock: a panic elsewhere leaves it usable.
    shared.queue.lock().unwrap_or_else(|e| e.into_inner())
}

/// Queues `sample`, dropping the oldest past `bounds` (the new one too if
/// it alone is past the byte bound); returns how many were dropped.
fn push(shared: &Shared, sample: Sample, bounds: Bounds) -> u64 {
    let n = sample.payload().len();
    let mut lost = 0;
    {
        let mut q = lock(shared);
        if n > bounds.bytes {
            return 1;
        }
        while !q.samples.is_empty()
            && (q.samples.len() >= bounds.samples.max(1) || q.bytes + n > bounds.bytes)
        {
            let (_, m) = q.samples.pop_front().expect("not empty");
            q.bytes -= m;
            lost += 1;
        }
        q.samples.push_back((sample, n));
        q.bytes += n;
    }
    shared.ready.notify_one();
    lost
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
        assert_eq!(inbox.recv().await.payload().to_bytes()[0], 36);
        session.close().await.unwrap();
    }
}
