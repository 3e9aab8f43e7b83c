//! Knowing when the topo-mapper comes and goes.
//!
//! The topo-mapper holds a liveliness token, [`keys::mapper_token`] (named
//! by its graph's epoch), for as long as it serves its graph. A consumer
//! of its deltas (the place-worker, the aggregator) watches the tokens:
//! when the mapper comes (back) up, the consumer asks for its snapshot at
//! once
//! ([`crate::wire::SnapshotBudget::mapper_up`]) instead of waiting for the
//! next delta or for the backoff of the resyncs that failed while it was
//! down. A mapper restarted from its log then gives what the consumers
//! missed before it died; one restarted without a log, its new (empty)
//! graph, even while the robot stands still and no delta comes.
//!
//! A limit: a mapper restored from its log within the lease of its dead
//! predecessor (10 s by default; a host that vanished without closing its
//! links) has the same token, and a router tells its clients nothing new.
//! Its consumers then catch up at the next delta, as without the watch.
//!
//! The token's events are counted, not queued: Zenoh's thread only bumps a
//! counter and wakes the service, so no burst of them can hold the
//! session's receive path up (see [`crate::inbox`]).

use std::sync::{Arc, Mutex};

use toponet_proto::{Name, keys};
use zenoh::sample::SampleKind;

use crate::wire::SnapshotBudget;
use crate::{Health, RuntimeError};

/// What happened to the topo-mapper's token since the last look.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mapper {
    /// A token was declared: a mapper is (back) up.
    Up,
    /// The token went, and none has come since: the mapper is gone (or
    /// out of reach).
    Down,
}

#[derive(Debug, Default)]
struct Seen {
    ups: u64,
    downs: u64,
}

#[derive(Debug, Default)]
struct Shared {
    seen: Mutex<Seen>,
    ready: tokio::sync::Notify,
}

/// The topo-mapper's liveliness token of one robot, watched.
pub struct MapperWatch {
    shared: Arc<Shared>,
    taken: Seen,
    _subscriber: zenoh::pubsub::Subscriber<()>,
}

impl MapperWatch {
    /// Watches `robot`'s topo-mapper tokens from now on. A mapper up
    /// already is mostly not reported (the consumer fetched its graph at
    /// start); where Zenoh tells of it later (a link that forms after the
    /// start), that costs one resync.
    pub async fn start(session: &zenoh::Session, robot: &Name) -> Result<Self, RuntimeError> {
        let shared = Arc::new(Shared::default());
        let s = Arc::clone(&shared);
        let subscriber = session
            .liveliness()
            .declare_subscriber(keys::mapper_tokens(robot))
            .callback(move |sample| {
                {
                    let mut seen = s.seen.lock().unwrap_or_else(|p| p.into_inner());
                    match sample.kind() {
                        SampleKind::Put => seen.ups += 1,
                        SampleKind::Delete => seen.downs += 1,
                    }
                }
                s.ready.notify_one();
            })
            .await
            .map_err(RuntimeError::zenoh)?;
        Ok(MapperWatch {
            shared,
            taken: Seen::default(),
            _subscriber: subscriber,
        })
    }

    /// The next change: [`Mapper::Up`] if a token came since the last
    /// look (whatever else happened: an old graph's token may go after a
    /// new one came), else [`Mapper::Down`] if one went. An Up that went
    /// again before the look still costs a resync, which fails and backs
    /// off as any does.
    /// Cancel-safe: nothing is taken until it returns.
    pub async fn changed(&mut self) -> Mapper {
        loop {
            if let Some(m) = self.take() {
                return m;
            }
            self.shared.ready.notified().await;
        }
    }

    fn take(&mut self) -> Option<Mapper> {
        let seen = self.shared.seen.lock().unwrap_or_else(|p| p.into_inner());
        let (up, down) = (seen.ups > self.taken.ups, seen.downs > self.taken.downs);
        self.taken = Seen {
            ups: seen.ups,
            downs: seen.downs,
        };
        if up {
            Some(Mapper::Up)
        } else if down {
            Some(Mapper::Down)
        } else {
            None
        }
    }
}

/// What a consumer does when the mapper comes or goes: counts it
/// (`mapper_up`, `mapper_down`) and logs it; on [`Mapper::Up`] a resync is
/// owed, due at once.
pub fn on_mapper(m: Mapper, snapshots: &mut SnapshotBudget, health: &Health) {
    match m {
        Mapper::Up => {
            health.incr("mapper_up");
            tracing::info!("topo-mapper up: asking for its snapshot");
            snapshots.mapper_up();
        }
        Mapper::Down => {
            health.incr("mapper_down");
            // Info, not a warning: an orderly shutdown stops the mapper
            // first. The count tells `toponet status`.
            tracing::info!(
                "topo-mapper gone (stopped or out of reach): serving the graph as it was"
            );
        }
    }
}

/// Declares `robot`'s topo-mapper token for graph `graph_epoch`: held
/// (the mapper is up) until the returned token is dropped.
pub async fn declare_mapper(
    session: &zenoh::Session,
    robot: &Name,
    graph_epoch: u64,
) -> Result<zenoh::liveliness::LivelinessToken, RuntimeError> {
    session
        .liveliness()
        .declare_token(keys::mapper_token(robot, graph_epoch))
        .await
        .map_err(RuntimeError::zenoh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    async fn peer(listen: Option<&str>, connect: Option<&str>) -> zenoh::Session {
        crate::open_session(&crate::SessionConfig {
            listen: listen.into_iter().map(String::from).collect(),
            connect: connect.into_iter().map(String::from).collect(),
            ..crate::SessionConfig::default()
        })
        .await
        .unwrap()
    }

    async fn within(w: &mut MapperWatch) -> Option<Mapper> {
        tokio::time::timeout(Duration::from_secs(10), w.changed())
            .await
            .ok()
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_mapper_coming_and_going_is_seen_on_another_session() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .unwrap()
            .port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let consumer = peer(Some(&endpoint), None).await;
        let mapper = peer(None, Some(&endpoint)).await;
        let robot = Name::new("r1").unwrap();
        let other = Name::new("r2").unwrap();
        let mut watch = MapperWatch::start(&consumer, &robot).await.unwrap();

        // Another robot's mapper is not this one's.
        let theirs = declare_mapper(&mapper, &other, 1).await.unwrap();
        let token = declare_mapper(&mapper, &robot, 1).await.unwrap();
        assert_eq!(within(&mut watch).await, Some(Mapper::Up));
        drop(token);
        assert_eq!(within(&mut watch).await, Some(Mapper::Down));
        // Gone and back before the consumer looks, and a new graph's token
        // before the old one's goes: it is up.
        let token = declare_mapper(&mapper, &robot, 1).await.unwrap();
        let _new = declare_mapper(&mapper, &robot, 2).await.unwrap();
        drop(token);
        let seen = |w: &MapperWatch| {
            let s = w.shared.seen.lock().unwrap();
            (s.ups, s.downs)
        };
        let deadline = std::time::Instant::now() + Duration::from_secs(10);
        while seen(&watch) != (3, 2) {
            assert!(std::time::Instant::now() < deadline, "{:?}", seen(&watch));
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(within(&mut watch).await, Some(Mapper::Up));
        drop(theirs);
        // Nothing more to see.
        assert!(
            tokio::time::timeout(Duration::from_millis(500), watch.changed())
                .await
                .is_err()
        );
    }
}
