//! A service's counters and rejected-input counts, published and served as
//! JSON under `semantic/<robot>/health/<service>`.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use toponet_proto::{Name, keys};
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

use crate::RuntimeError;

/// Shared counters of one service instance (cheap to clone).
#[derive(Clone, Debug)]
pub struct Health {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    service: String,
    instance: String,
    started: Instant,
    counts: Mutex<Counts>,
}

#[derive(Debug, Default)]
struct Counts {
    counters: BTreeMap<String, u64>,
    rejected: BTreeMap<String, u64>,
}

impl Health {
    /// Counters for `service`, instance `instance`.
    pub fn new(service: &str, instance: &str) -> Self {
        Health {
            inner: Arc::new(Inner {
                service: service.into(),
                instance: instance.into(),
                started: Instant::now(),
                counts: Mutex::new(Counts::default()),
            }),
        }
    }

    fn counts(&self) -> std::sync::MutexGuard<'_, Counts> {
        // A panic while holding this lock leaves plain integers behind; keep counting.
        self.inner.counts.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Adds `n` to counter `name`.
    pub fn add(&self, name: &str, n: u64) {
        *self.counts().counters.entry(name.into()).or_default() += n;
    }

    /// Adds one to counter `name`.
    pub fn incr(&self, name: &str) {
        self.add(name, 1);
    }

    /// Counts one rejected input for `reason` and logs it.
    pub fn reject(&self, reason: &str, detail: impl std::fmt::Display) {
        tracing::warn!(service = %self.inner.service, reason, "rejected input: {detail}");
        *self.counts().rejected.entry(reason.into()).or_default() += 1;
    }

    /// Current value of counter `name`.
    pub fn counter(&self, name: &str) -> u64 {
        self.counts().counters.get(name).copied().unwrap_or(0)
    }

    /// Total rejected inputs.
    pub fn rejected_total(&self) -> u64 {
        self.counts().rejected.values().sum()
    }

    /// The report as a proto message.
    pub fn report(&self) -> toponet_proto::Health {
        let c = self.counts();
        toponet_proto::Health::new(
            self.inner.service.clone(),
            self.inner.instance.clone(),
            crate::wall_clock(),
            self.inner.started.elapsed().as_secs_f64(),
            c.counters.clone(),
            c.rejected.clone(),
        )
    }
}

/// Publishes `health` every `interval` and answers queries for it, until
/// `shutdown` resolves.
pub async fn serve_health(
    session: zenoh::Session,
    robot: Name,
    service: Name,
    health: Health,
    interval: Duration,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let key = keys::semantic_health(&robot, &service);
    let queryable = session
        .declare_queryable(key.clone())
        .await
        .map_err(RuntimeError::zenoh)?;
    let mut tick = tokio::time::interval(interval.max(Duration::from_millis(10)));
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let payload = toponet_proto::encode_json(&health.report());
                if let Err(e) = session
                    .put(key.clone(), payload)
                    .encoding(Encoding::APPLICATION_JSON)
                    .congestion_control(CongestionControl::Drop)
                    .await
                {
                    tracing::debug!("health put failed: {e}");
                }
            }
            query = queryable.recv_async() => {
                let Ok(query) = query else { break };
                let payload = toponet_proto::encode_json(&health.report());
                if let Err(e) = query.reply(key.clone(), payload).encoding(Encoding::APPLICATION_JSON).await {
                    tracing::debug!("health reply failed: {e}");
                }
                // Dropping the query sends the final reply.
            }
            () = &mut shutdown => break,
        }
    }
    Ok(())
}

/// A running [`serve_health`] task and the switch that stops it.
pub struct HealthTask {
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<Result<(), RuntimeError>>,
}

impl HealthTask {
    /// Starts publishing and serving `health` under
    /// `semantic/<robot>/health/<service>` every `interval`.
    pub fn spawn(
        session: &zenoh::Session,
        robot: &Name,
        service: Name,
        health: &Health,
        interval: Duration,
    ) -> Self {
        let (stop, rx) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(serve_health(
            session.clone(),
            robot.clone(),
            service,
            health.clone(),
            interval,
            crate::shutdown_of(rx),
        ));
        HealthTask { stop, task }
    }

    /// The counters of service `service` of `robot` (instance: the
    /// session id), published and served under
    /// `semantic/<robot>/health/<service>` every `interval_ms`: what every
    /// service does first.
    pub fn start(
        session: &zenoh::Session,
        robot: &Name,
        service: &str,
        interval_ms: u64,
    ) -> Result<(Health, Self), RuntimeError> {
        let name = Name::new(service).map_err(|e| RuntimeError::Config(e.to_string()))?;
        let health = Health::new(service, &session.zid().to_string());
        let task = HealthTask::spawn(
            session,
            robot,
            name,
            &health,
            Duration::from_millis(interval_ms),
        );
        Ok((health, task))
    }

    /// Stops the task and waits for it.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_and_rejections_add_up() {
        let h = Health::new("svc", "i1");
        h.incr("scans");
        h.add("scans", 2);
        h.reject("scan_decode", "bad");
        h.reject("scan_decode", "bad");
        h.reject("pose_decode", "bad");
        let r = h.report();
        assert_eq!(r.counters["scans"], 3);
        assert_eq!(r.rejected["scan_decode"], 2);
        assert_eq!(h.rejected_total(), 3);
        assert_eq!((r.service.as_str(), r.instance.as_str()), ("svc", "i1"));
    }
}
